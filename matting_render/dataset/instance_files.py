"""The files of a rendered image (used by `render` and `annotate` alike): the writer of each map of maps.MAPS
(RGB, depth, masks, xyz, the decoded matte's flow and rho, ...) from Blender's raw.npz and the matte frames, an
instance's scene_gt_info (bbox, pixel counts) and its scene_rfa entry."""
from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np


def bbox(ys: np.ndarray, xs: np.ndarray) -> list[int]:
    """BOP's calc_2d_bbox: [x_min, y_min, x_max - x_min, y_max - y_min]; [-1, -1, -1, -1] when empty."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def amodal_extent(mask: np.ndarray, K, R, t, mesh) -> tuple[int, list[int]]:
    """(px_count_all, bbox_obj) as BOP's calc_gt_info gives them: over the whole silhouette, truncated part
    included. BOP renders on a canvas 3x the image; here Blender's amodal mask is kept inside the image and only
    an object that reaches past the frame is z-buffered on that canvas for the part outside."""
    from ..depth_render import mesh_arrays, render_depth
    from ..geometry import project

    h, w = mask.shape
    verts, faces = mesh_arrays(mesh)
    uv = project(K, verts @ np.asarray(R, np.float64).reshape(3, 3).T + np.asarray(t, np.float64))
    if uv.min() >= 0 and uv[:, 0].max() <= w - 1 and uv[:, 1].max() <= h - 1:   # no pixel centre outside
        ys, xs = np.nonzero(mask)
        return int(mask.sum()), bbox(ys, xs)
    K_big = np.asarray(K, np.float64).reshape(3, 3).copy()
    K_big[0, 2] += w
    K_big[1, 2] += h
    big = render_depth((verts, faces), R, t, K_big, 3 * w, 3 * h) > 0
    big[h:2 * h, w:2 * w] = mask
    ys, xs = np.nonzero(big)
    return int(big.sum()), bbox(ys - h, xs - w)


def gt_info(mask: np.ndarray, visib: np.ndarray, depth_valid: np.ndarray, px_count_all: int,
            box_obj: list[int]) -> dict:
    vis = int(visib.sum())
    ys, xs = np.nonzero(visib)
    return {"bbox_obj": box_obj, "bbox_visib": bbox(ys, xs), "px_count_all": px_count_all,
            "px_count_valid": int((mask & depth_valid).sum()), "px_count_visib": vis,
            "visib_fract": float(vis / px_count_all) if px_count_all > 0 else 0.0}


def to_model_xyz(pos_cam: np.ndarray, R, t, mask: np.ndarray) -> np.ndarray:
    """Camera-frame first-hit points (mm) -> model coordinates, 0 outside the mask."""
    xyz = (pos_cam.astype(np.float64) - np.asarray(t)) @ np.asarray(R)   # R^T (X - t), row vectors
    return np.where(mask[..., None], xyz, 0.0).astype(np.float32)


def instance_passes(raw: dict, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Instance k's amodal mask and first-hit camera positions (mm) from render_scene.py's raw.npz: the passes of
    the instance rendered alone when the image has several bodies, else those of the whole image."""
    return (raw.get(f"amodal_index_{k}", raw["index"]) == k + 1,
            raw.get(f"amodal_position_{k}", raw["position"]))


class Passes:
    """What the map writers read (maps.MAPS): one image's raw.npz from render_scene.py and, for instance k, its
    pose and matte frame folder; the matte is decoded once, on first use."""

    def __init__(self, raw: dict, k: int | None = None, R=None, t=None, frames: Path | None = None,
                 effects=None, effects_seed=None):
        self.raw, self.k, self.R, self.t, self.frames = raw, k, R, t, frames
        self.effects, self.effects_seed = effects, effects_seed   # sensor.SensorEffects of the RGB (None: none)

    @cached_property
    def amodal(self) -> tuple[np.ndarray, np.ndarray]:
        return instance_passes(self.raw, self.k)

    @cached_property
    def matte(self):
        from ..matte.decode import decode_folder
        return decode_folder(self.frames)

    @property
    def manifest(self) -> dict:
        from ..io import read_json
        return read_json(Path(self.frames) / "manifest.json")


# The writers of maps.MAPS, writer(path, passes), each named in its row.
def write_rgb(path, p: Passes) -> None:
    from ..io import write_png
    from .sensor import apply_effects

    rgb = (np.clip(p.raw["rgb"], 0, 1) * 255 + 0.5).astype(np.uint8)
    write_png(path, rgb if p.effects is None else apply_effects(rgb, p.effects, p.effects_seed))


def write_depth(path, p: Passes) -> None:
    from ..bop import DEPTH_SCALE
    from ..io import write_png
    z = np.where(p.raw["index"] > 0, p.raw["position"][..., 2], 0.0)
    write_png(path, np.clip(np.rint(z / DEPTH_SCALE), 0, 65535).astype(np.uint16))


def write_mask(path, p: Passes) -> None:
    _write_mask(path, p.amodal[0])


def write_mask_visib(path, p: Passes) -> None:
    _write_mask(path, p.raw["index"] == p.k + 1)


def write_xyz(path, p: Passes) -> None:
    from ..io import write_rgb_exr
    mask, pos = p.amodal
    write_rgb_exr(path, to_model_xyz(pos, p.R, p.t, mask))


def write_flow(path, p: Passes) -> None:
    from ..io import write_flow_exr
    write_flow_exr(path, p.matte.flow, p.matte.valid)


def write_rho(path, p: Passes) -> None:
    from ..io import write_gray_exr
    write_gray_exr(path, np.clip(p.matte.rho, 0.0, 1.0))


def write_mask_matte(path, p: Passes) -> None:
    _write_mask(path, p.matte.mask)


def _write_mask(path, mask: np.ndarray) -> None:
    from ..io import write_png
    write_png(path, mask.astype(np.uint8) * 255)


def write_maps(maps, path_of, p: Passes) -> None:
    """Write each map of `maps` (maps.OutputMap rows) to path_of(row) with its writer."""
    for m in maps:
        globals()[m.writer](path_of(m), p)


def rfa_entry(obj_id: int, screen_depth: float, ior: float, man: dict, matte, recipe, blender: str,
              **renderer) -> dict:
    """An instance's scene_rfa.json entry (docs/FORMATS.md): the recipe (`recipe.MatteRecipe`) as Blender applied
    it (its frame manifest: adaptive sampling only above RHO_MIN_SAMPLES); `renderer`: further settings to record."""
    made = man.get("renderer", {})
    code_samples = int(made.get("code_samples", 1))
    how = {k: made[k] for k in ("rho_estimator", "rho_noise_threshold", "frames_stacked") if k in made}
    return {"obj_id": int(obj_id), "screen_depth_mm": float(screen_depth), "ior": float(ior), "code": man["code"],
            "renderer": {"engine": "CYCLES", "blender": blender, "code_samples": code_samples,
                         "rho_samples": int(recipe.rho_samples), "bsdf_code": "refraction", "bsdf_rho": "glass", **how,
                         **renderer},
            "valid_px": int((matte.valid & matte.mask).sum())}
