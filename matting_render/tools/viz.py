"""Contact sheets of a rendered dataset: one row per instance, a panel per map that has one in maps.MAPS (RGB crop,
flow wheel, rho, masks, xyz)."""
from __future__ import annotations

import numpy as np

from .. import maps
from ..errors import InputError

PANELS = tuple(m.name for m in maps.PANELS)   # the columns: the maps with a panel, in the table's order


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


class _Sheet:
    """What the panels of one instance share: the instance, its crop, its model's box, its matte (read once)."""

    def __init__(self, inst, model_info: dict):
        from .. import bop

        self.inst, self.info = inst, model_info
        self.rgb = bop.read_rgb(inst)
        x0, y0, x1, y1 = crop_box(inst.info, inst.width, inst.height)
        self.crop = (slice(y0, y1), slice(x0, x1))
        self.matte = bop.read_matte(inst)


def _rgb(sh: _Sheet, name: str) -> np.ndarray:
    return sh.rgb[sh.crop]


def _flow(sh: _Sheet, name: str) -> np.ndarray:
    from ..matte.flowviz import flow_to_color

    m, inside = sh.matte, sh.matte.mask[sh.crop]
    return flow_to_color(m.flow[sh.crop], m.valid[sh.crop] & inside | ~inside)   # outside: white (zero flow)


def _gray(sh: _Sheet, name: str) -> np.ndarray:
    from ..io import read_gray_exr

    return (np.clip(read_gray_exr(sh.inst.path(name))[sh.crop], 0, 1) * 255).astype(np.uint8)


def _mask(sh: _Sheet, name: str) -> np.ndarray:
    from ..io import read_image

    return read_image(sh.inst.path(name))[sh.crop]


def _xyz(sh: _Sheet, name: str) -> np.ndarray:
    from .. import bop

    i = sh.info
    lo = np.array([i["min_x"], i["min_y"], i["min_z"]])
    ext = np.array([i["size_x"], i["size_y"], i["size_z"]])
    img = np.where(sh.matte.mask[..., None], np.clip((bop.read_xyz(sh.inst) - lo) / ext, 0, 1), 1.0)
    return (img[sh.crop] * 255 + 0.5).astype(np.uint8)


# maps.OutputMap.panel -> its drawing (sheet, map name) -> uint8 crop
PANEL_DRAW = {"rgb": _rgb, "flow": _flow, "gray": _gray, "mask": _mask, "xyz": _xyz}


def instance_panels(inst, model_info: dict, size: int = 128) -> list:
    """The panels (uint8 RGB, size x size) of one instance (bop.Instance), one per map of maps.PANELS."""
    sh = _Sheet(inst, model_info)
    return [_fit(PANEL_DRAW[m.panel](sh, m.name), size) for m in maps.PANELS]


def contact_sheet(dataset, max_instances: int = 24, size: int = 128) -> np.ndarray:
    """Stack instance rows of every split (train_pbr first), at most `max_instances` rows."""
    from .. import bop

    insts = bop.instances(dataset)[:max_instances]
    if not insts:
        raise InputError(dataset, "no rendered instances (SPLIT/SCENE/scene_gt.json) found")
    minfo = bop.read_models_info(dataset)
    rows = [header_row(size)]
    for inst in insts:
        panels = instance_panels(inst, bop.model_info(minfo, inst.obj_id, dataset), size)
        rows.append(_join(panels, axis=1))
    return _join(rows, axis=0)


TITLES = {"rgb": "RGB", "mask": "mask (amodal)", "mask_visib": "visible mask"}   # else the map's name
HEADER_PX = 40


def _join(tiles: list, axis: int) -> np.ndarray:
    """Tiles side by side (axis 1) or stacked (axis 0) with 4-px white gaps."""
    shape = list(tiles[0].shape)
    shape[axis] = 4
    gap = np.full(shape, 255, np.uint8)
    return np.concatenate(sum(([t, gap] for t in tiles), [])[:-1], axis=axis)


def header_row(size: int = 128) -> np.ndarray:
    """Column titles over the panels, and the flow's colour key (direction -> hue, length -> saturation)."""
    import cv2

    from ..matte.flowviz import wheel_legend

    tiles = []
    for m in maps.PANELS:
        tile = np.full((HEADER_PX, size, 3), 255, np.uint8)
        title = TITLES.get(m.name, m.name)
        x = 4
        if m.panel == "flow":
            key = wheel_legend(HEADER_PX - 4)
            tile[2:2 + key.shape[0], 2:2 + key.shape[1]] = key
            x = HEADER_PX + 2
        width = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
        scale = min(0.45, 0.45 * (size - x - 2) / max(1, width))    # long titles shrink to fit their column
        cv2.putText(tile, title, (x, HEADER_PX // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(tile)
    return _join(tiles, axis=1)
