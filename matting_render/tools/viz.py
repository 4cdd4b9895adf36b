"""Contact sheets of a rendered dataset: one row per instance (RGB crop, flow wheel, rho, masks, xyz)."""
from __future__ import annotations

import numpy as np

from ..errors import InputError

PANELS = ("rgb", "flow", "rho", "mask", "mask_visib", "xyz")


def crop_box(info: dict, width: int, height: int, pad: float = 0.15) -> tuple[int, int, int, int]:
    """A square box (x0, y0, x1, y1) around the instance, padded, clipped to the image."""
    x, y, w, h = info["bbox_obj"]
    if info.get("bbox_visib", [-1])[0] >= 0:
        x, y, w, h = info["bbox_visib"]
    s = max(w, h) * (1 + 2 * pad) + 2
    cx, cy = x + w / 2, y + h / 2
    x0, y0 = int(max(0, np.floor(cx - s / 2))), int(max(0, np.floor(cy - s / 2)))
    x1, y1 = int(min(width, np.ceil(cx + s / 2))), int(min(height, np.ceil(cy + s / 2)))
    return x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)


def _fit(img: np.ndarray, size: int) -> np.ndarray:
    import cv2
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    h, w = img.shape[:2]
    s = size / max(h, w)
    img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_NEAREST)
    canvas = np.full((size, size, 3), 255, np.uint8)
    canvas[:img.shape[0], :img.shape[1]] = img
    return canvas


def instance_panels(inst, model_info: dict, size: int = 128) -> list:
    """The six panels (uint8 RGB, size x size) of one instance (bop.Instance)."""
    from .. import bop
    from ..io import read_image
    from ..matte.flowviz import flow_to_color

    rgb = bop.read_rgb(inst)
    x0, y0, x1, y1 = crop_box(inst.info, inst.width, inst.height)
    crop = (slice(y0, y1), slice(x0, x1))
    m = bop.read_matte(inst)
    mask = read_image(inst.path("mask"))
    visib = read_image(inst.path("mask_visib"))
    xyz = bop.read_xyz(inst)
    lo = np.array([model_info["min_x"], model_info["min_y"], model_info["min_z"]])
    ext = np.array([model_info["size_x"], model_info["size_y"], model_info["size_z"]])
    xyz_img = np.where(m.mask[..., None], np.clip((xyz - lo) / ext, 0, 1), 1.0)
    inside = m.mask[crop]
    fl = flow_to_color(m.flow[crop], m.valid[crop] & inside | ~inside)   # outside the object: white (zero flow)
    return [_fit(p, size) for p in (rgb[crop], fl, (np.clip(m.rho[crop], 0, 1) * 255).astype(np.uint8),
                                    mask[crop], visib[crop], (xyz_img[crop] * 255 + 0.5).astype(np.uint8))]


def contact_sheet(dataset, max_instances: int = 24, size: int = 128) -> np.ndarray:
    """Stack instance rows of every split (train_pbr first), at most `max_instances` rows."""
    from .. import bop

    insts = bop.instances(dataset)[:max_instances]
    if not insts:
        raise InputError(dataset, "no rendered instances (SPLIT/SCENE/scene_gt.json) found")
    minfo = bop.read_models_info(dataset)
    rows = []
    for inst in insts:
        panels = instance_panels(inst, bop.model_info(minfo, inst.obj_id, dataset), size)
        gap = np.full((size, 4, 3), 255, np.uint8)
        rows.append(np.concatenate(sum(([p, gap] for p in panels), [])[:-1], axis=1))
    gap = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate(sum(([r, gap] for r in rows), [])[:-1], axis=0)
