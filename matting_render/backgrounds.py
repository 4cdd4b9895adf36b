"""Background images, the one generator for renders, composites and training (numpy and OpenCV; nothing is
downloaded): procedural textures or photos from a folder, and the sRGB <-> linear transfer functions.

Each function says its colour space in its name. Renders show sRGB-encoded 8-bit values on the screen; the
compositing equation is linear in radiance, so training composites take `*_linear` images.
Textured content matters: refractive flow is only visible (and only learnable) where the background varies.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def _pattern(rng, xx, yy) -> np.ndarray:
    """A random mixing field in [0, 1] (HxWx1): checkers, stripes, smooth blobs, or a gradient with grid lines."""
    kind = int(rng.integers(4))
    if kind == 0:     # checkers, random size and rotation
        a, s = rng.uniform(0, np.pi), rng.uniform(8, 40)
        u, v = np.cos(a) * xx + np.sin(a) * yy, -np.sin(a) * xx + np.cos(a) * yy
        return ((np.floor(u / s) + np.floor(v / s)) % 2)[..., None]
    if kind == 1:     # stripes
        a, s = rng.uniform(0, np.pi), rng.uniform(4, 30)
        return (0.5 + 0.5 * np.sin((np.cos(a) * xx + np.sin(a) * yy) * 2 * np.pi / s))[..., None]
    if kind == 2:     # smooth blobs: a sum of random sinusoids
        m = np.zeros_like(xx)
        for _ in range(6):
            f = rng.uniform(0.005, 0.05, 2)
            m += (np.sin(f[0] * xx * 2 * np.pi + rng.uniform(0, 6.3))
                  * np.sin(f[1] * yy * 2 * np.pi + rng.uniform(0, 6.3)))
        return ((m - m.min()) / (np.ptp(m) + 1e-9))[..., None]
    a = rng.uniform(0, 2 * np.pi)   # gradient with grid lines
    g = np.cos(a) * xx + np.sin(a) * yy
    m = ((g - g.min()) / (np.ptp(g) + 1e-9))[..., None]
    s = int(rng.integers(10, 40))
    return np.where(((xx % s) < 2)[..., None] | ((yy % s) < 2)[..., None], 1 - m, m)


def procedural_background_srgb(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A random texture (HxWx3 float32 in [0, 1], sRGB-encoded) in two contrasting colours, plus fine noise."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    c1 = rng.uniform(0, 1, 3)
    c2 = np.clip(1 - c1 + rng.uniform(-0.25, 0.25, 3), 0, 1)   # a contrasting second colour
    m = _pattern(rng, xx, yy)
    img = (1 - m) * c1 + m * c2
    img += rng.normal(0, 0.03, img.shape)      # fine texture
    return np.clip(img, 0, 1).astype(np.float32)


def photo_files(folder) -> list[Path]:
    """The photos (png, jpg, ...) below `folder`, sorted; none, or no folder, is an InputError."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "background folder not found")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES)
    if not files:
        raise InputError(folder, "no images (png/jpg/...) in the background folder")
    return files


def photo_background_srgb(paths: list, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A random photo of `paths`, a random crop of its aspect (60-100 % of the largest), resized (sRGB 0..1)."""
    import cv2

    from .io import read_image, to_unit_float

    img = to_unit_float(read_image(paths[int(rng.integers(len(paths)))]))
    img = np.repeat(img[..., None], 3, -1) if img.ndim == 2 else img[..., :3]
    h, w = img.shape[:2]
    s = min(w / width, h / height) * rng.uniform(0.6, 1.0)
    cw, ch = max(1, int(width * s)), max(1, int(height * s))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    return cv2.resize(img[y0:y0 + ch, x0:x0 + cw], (width, height), interpolation=cv2.INTER_AREA)


class BackgroundSource:
    """Backgrounds from a folder of photos, or procedural ones when no folder is given."""

    def __init__(self, folder=None):
        self.files = photo_files(folder) if folder else []

    def srgb(self, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
        if self.files:
            return photo_background_srgb(self.files, width, height, rng)
        return procedural_background_srgb(width, height, rng)

    def linear(self, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
        return srgb_to_linear(self.srgb(width, height, rng))
