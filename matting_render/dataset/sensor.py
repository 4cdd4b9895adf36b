"""What a real camera does to the RGB, and to nothing else (issue 29): exposure, white balance, blur, sensor noise
and JPEG compression, each drawn per image from a `render:` range that is off by default ([0, 0] or null).

The ground truth (masks, depth, xyz, flow, rho) stays exact: only `rgb/` is degraded. The draws come from a
stream of their own, seeded by the split and the image (resumed and sharded runs draw the same), and each image's
values are recorded in its scene_camera.json entry as `"rgb_effects"`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

EFFECTS_STREAM = 4099   # the per-image effect draws' stream


@dataclass(frozen=True)
class SensorEffects:
    """One image's effects; the defaults change nothing."""

    exposure_ev: float = 0.0          # brightness x 2^ev
    white_balance: tuple = (1.0, 1.0, 1.0)   # per-channel gains (R, G, B)
    blur_px: float = 0.0              # Gaussian sigma in pixels
    noise: float = 0.0                # Gaussian sigma in 8-bit levels / 255 (signal-independent)
    jpeg_quality: int | None = None   # the image passes through JPEG at this quality; None: never

    @property
    def active(self) -> bool:
        return self != SensorEffects()

    def record(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def draw_effects(render, split_seed: int, im_id: int) -> SensorEffects:
    """The image's effects from render.exposure_ev, white_balance, blur_px, noise and jpeg_quality ranges."""
    rng = np.random.default_rng([int(split_seed), int(im_id), EFFECTS_STREAM])
    spread = float(rng.uniform(*render.white_balance))          # drawn first whatever is on: stable streams
    gains = 1.0 + spread * rng.uniform(-1.0, 1.0, 3)
    ev, blur, noise = (float(rng.uniform(*r)) for r in (render.exposure_ev, render.blur_px, render.noise))
    quality = int(rng.integers(render.jpeg_quality[0], render.jpeg_quality[1] + 1)) if render.jpeg_quality else None
    return SensorEffects(ev, tuple(float(g) for g in gains) if spread else (1.0, 1.0, 1.0), blur, noise, quality)


def apply_effects(rgb8: np.ndarray, fx: SensorEffects, seed) -> np.ndarray:
    """HxWx3 uint8 RGB as written without effects -> with them (uint8); `seed` drives the noise."""
    if not fx.active:
        return rgb8
    import cv2

    img = rgb8.astype(np.float32) / 255.0
    img = img * np.float32(2.0 ** fx.exposure_ev) * np.asarray(fx.white_balance, np.float32)
    if fx.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), fx.blur_px)
    if fx.noise > 0:
        img = img + np.random.default_rng(seed).normal(0.0, fx.noise, img.shape).astype(np.float32)
    out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if fx.jpeg_quality is not None:
        _, buf = cv2.imencode(".jpg", np.ascontiguousarray(out[..., ::-1]),
                              [cv2.IMWRITE_JPEG_QUALITY, int(fx.jpeg_quality)])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out
