"""Textures for a tabletop's table and walls when no photo folder is given (scene.surroundings: room): photos that
installed packages ship, or one of Blender's procedural textures, each with a random scale, rotation, tint and
roughness. Nothing is downloaded.

The bank holds scikit-image's and matplotlib's bundled pictures except the photos the ablation study holds out
(bench/ablation.py's PHOTOS_OF: people, animals, food, machines, space, microscopy), so that a training config
never sees its test backgrounds. A texture is a plain dict (records.Tabletop.table_look / wall_look), drawn by
`draw_texture` and built by blender_scripts/render_scene.py's `look_material`.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

# bench/ablation.py's held-out photos, by file stem in skimage/data
HELD_OUT = ("astronaut", "chelsea", "coffee", "rocket", "motorcycle_left", "motorcycle_right", "hubble_deep_field",
            "ihc", "retina")
# mid-bright pictures of surfaces and scenes: not text or test charts (page, text, chessboards, phantom, logos),
# not mostly black ones (coins, moon, horse, cell and microscopy images would darken a room)
BANK = {"skimage": ("data", ("brick.png", "camera.png", "grass.png", "gravel.png", "color.png")),
        "matplotlib": ("mpl-data/sample_data", ("grace_hopper.jpg",))}
PROCEDURAL = ("noise", "voronoi", "wave", "checker", "brick", "magic")
PHOTO_SHARE = 0.5      # of the textures drawn from the bank when it holds photos


def bank_photos() -> list[str]:
    """The bank's photo files present in this environment, sorted (the order draws index)."""
    out = []
    for package, (sub, names) in BANK.items():
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            continue
        folder = Path(list(spec.submodule_search_locations)[0]) / sub
        out += [str(folder / n) for n in names if (folder / n).is_file() and Path(n).stem not in HELD_OUT]
    return sorted(out)


def draw_texture(rng: np.random.Generator, photos: list[str], scale_mm=(150.0, 900.0)) -> dict:
    """One texture: a bank photo (tinted) with probability PHOTO_SHARE, else a procedural one between two random
    colours; a random tile size in `scale_mm`, rotation, roughness."""
    look = {"scale_mm": float(rng.uniform(*scale_mm)), "rotation_deg": float(rng.uniform(0, 360)),
            "roughness": float(rng.uniform(0.2, 0.95)),
            "colors": [rng.uniform(0.15, 0.85, 3).tolist(), rng.uniform(0.15, 0.85, 3).tolist()]}
    if photos and rng.uniform() < PHOTO_SHARE:
        tint = 1.0 - rng.uniform(0.0, 0.3, 3)          # photos stay recognisable: a mild colour cast
        return {"kind": "photo", "path": photos[int(rng.integers(len(photos)))], "tint": tint.tolist(), **look}
    return {"kind": PROCEDURAL[int(rng.integers(len(PROCEDURAL)))], "detail": float(rng.uniform(0.0, 8.0)), **look}
