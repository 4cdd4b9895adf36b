"""Every asset file a dataset config points at, opened and checked before anything is rendered.

Blender renders a file it cannot read as its missing-texture magenta (an image) or as nothing (an environment
map, a mesh) and exits 0, so a damaged download would silently become a wrong dataset. Each table texture,
environment map, distractor mesh and background photo is decoded here once; the first bad one is an InputError
naming the file and the config key that led to it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import ASSET_FOLDERS, DatasetConfig, asset_files
from ..errors import InputError


def check_image(path: Path, key: str, hdr: bool = False) -> None:
    """A PNG/JPG (or, `hdr`, a .hdr/.exr environment map) that decodes to a non-empty, finite image."""
    from ..io import read_image

    try:
        img = read_image(path)
    except InputError as e:
        raise InputError(path, f"{key}: not a readable image ({e.problem})") from None
    if img.size == 0 or min(img.shape[:2]) < 1:
        raise InputError(path, f"{key}: empty image")
    if img.dtype.kind == "f" and not np.isfinite(img).all():
        raise InputError(path, f"{key}: holds NaN or infinite pixels")
    if hdr and img.dtype.kind == "f" and (img < 0).any():
        raise InputError(path, f"{key}: holds negative radiance")


def check_mesh(path: Path, key: str) -> None:
    """A mesh file trimesh reads, with faces and finite vertices."""
    from ..io import read_mesh

    try:
        mesh = read_mesh(path)
    except InputError as e:
        raise InputError(path, f"{key}: not a readable mesh ({e.problem})") from None
    if not np.isfinite(mesh.vertices).all():
        raise InputError(path, f"{key}: NaN or infinite vertices")


CHECKS = {"table_textures_dir": check_image,
          "hdri_dir": lambda p, key: check_image(p, key, hdr=True),
          "distractors_dir": check_mesh}


def check_assets(cfg: DatasetConfig) -> int:
    """Open every asset file of `cfg` (scene.table_textures_dir, hdri_dir, distractors_dir,
    render.backgrounds_dir); returns how many were checked."""
    from ..backgrounds import photo_files

    n = 0
    for key, suffixes in ASSET_FOLDERS.items():
        folder = getattr(cfg.scene, key)
        for f in asset_files(folder, suffixes) if folder else []:
            CHECKS[key](Path(f), f"scene.{key}")
            n += 1
    if cfg.render.backgrounds == "dir":
        for f in photo_files(cfg.render.backgrounds_dir):
            check_image(Path(f), "render.backgrounds_dir")
            n += 1
    return n
