"""COCO instance annotations per scene (`scene_gt_coco.json`), as the BOP toolkit's `scripts/calc_gt_coco.py`
writes them, so that a detector (ReFlow6D needs 2D boxes at test time) trains on the same data.

Per image (id = im_id, `file_name` relative to the scene folder) and GT instance: `bbox` the amodal box of
`mask/` (annotate datasets without one: `mask_matte/`), `segmentation` the uncompressed RLE (column-major, COCO's
`{"counts", "size"}`) of `mask_visib/`, `area` its pixel count, `ignore` true below visib_fract 0.1 (the BOP
toolkit's default), `category_id` the obj_id. Instances without a visible pixel are left out, as the toolkit
does. No time stamps (the toolkit's `date_created`), so that sharded and unsharded runs write the same bytes.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import bop
from ..errors import InputError
from ..io import read_json, write_json

COCO_FILE = "scene_gt_coco.json"
IGNORE_BELOW = 0.1          # visib_fract under which an annotation is marked ignore (calc_gt_coco.py)
WRITER = "matting-render"   # info.contributor: annotate rewrites only the files it wrote


def rle(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE of a bool HxW mask: run lengths in column-major order, starting with a 0-run."""
    flat = np.asarray(mask, bool).ravel(order="F")
    if flat.size == 0:
        return {"counts": [], "size": list(mask.shape)}
    edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate(([0], edges, [flat.size])))
    counts = ([0] if flat[0] else []) + runs.tolist()
    return {"counts": [int(c) for c in counts], "size": [int(s) for s in mask.shape]}


def bbox(mask: np.ndarray) -> list[int] | None:
    """[x, y, width, height] of the mask's pixels (inclusive extent), None when empty."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return None
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def amodal_kind(inst: bop.Instance) -> str | None:
    """The folder holding the instance's amodal mask: mask/ (BOP's), else annotate's mask_matte/; None: neither."""
    for kind in ("mask", "mask_matte"):
        if inst.path(kind).is_file():
            return kind
    return None


def annotation(inst: bop.Instance, ann_id: int) -> dict | None:
    """The COCO annotation of one instance (None: no visible pixel); masks read and size-checked by bop.py."""
    kind = amodal_kind(inst)
    if kind is None:
        raise InputError(inst.path("mask"), "no amodal mask (mask/ or mask_matte/) for the COCO box")
    visib = bop.read_instance_mask(inst, "mask_visib")
    box = bbox(bop.read_instance_mask(inst, kind))
    if box is None or not visib.any():
        return None
    return {"id": ann_id, "image_id": inst.im_id, "category_id": inst.obj_id, "iscrowd": 0,
            "area": int(visib.sum()), "bbox": box, "segmentation": rle(visib), "width": inst.width,
            "height": inst.height, "ignore": bool(inst.visib_fract < IGNORE_BELOW)}


def categories(root) -> list[dict]:
    """Every obj_id of models_info with its objects.yaml name: the same list in every scene's file."""
    names = bop.object_names(root)
    return [{"id": o, "name": names.get(o, str(o)), "supercategory": "object"}
            for o in sorted(bop.read_models_info(root))]


def scene_coco(root, scene: bop.Scene, insts: list[bop.Instance], cats: list[dict]) -> dict:
    """The COCO file of one scene from its instances (bop.scene_instances): every image of scene_gt.json, every
    instance with a visible pixel."""
    width, height = bop.image_size(root, scene)
    images = [{"id": int(im_id), "width": width, "height": height,
               "file_name": os.path.relpath(bop.image_path(scene.dir, "rgb", im_id), scene.dir)}
              for im_id in sorted(scene.gt)]
    anns = []
    for inst in insts:
        a = annotation(inst, len(anns) + 1)
        if a is not None:
            anns.append(a)
    return {"info": {"description": f"{scene.split}/{scene.scene_id:06d}", "contributor": WRITER,
                     "url": "https://github.com/thodan/bop_toolkit (format)", "version": "1.0"},
            "licenses": [], "categories": cats, "images": images, "annotations": anns}


def written_by_us(path: Path) -> bool:
    """The file does not exist, or this package wrote it (a dataset's own COCO file is never replaced)."""
    if not path.is_file():
        return True
    try:
        return read_json(path).get("info", {}).get("contributor") == WRITER
    except (InputError, AttributeError):
        return False


def has_masks(insts: list[bop.Instance]) -> bool:
    """Every instance has a mask_visib/ file and an amodal mask: what the COCO file needs."""
    return all(i.path("mask_visib").is_file() and amodal_kind(i) for i in insts)


def write_split_coco(root, split: str, own_only: bool = False) -> int:
    """scene_gt_coco.json in every scene of `split`; `own_only` (annotate, on someone's dataset): skip scenes whose
    file another tool wrote or whose masks are not all there. Returns the number of files written."""
    n, cats = 0, categories(root)
    for scene in bop.read_split(root, split).values():
        path = scene.dir / COCO_FILE
        if own_only and not written_by_us(path):
            continue
        insts = bop.scene_instances(root, scene)
        if own_only and not has_masks(insts):
            continue
        write_json(path, scene_coco(root, scene, insts, cats), indent=None)
        n += 1
    return n
