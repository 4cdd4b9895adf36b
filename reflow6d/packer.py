"""Writing a pack (reflow6d.pack's format) from a BOP folder with mattes: the `reflow6d pack` command's work.

Reads the folder with the loader's own code (BOPMatteDataset: the same instances, frames, boxes, surface samples
and region centres as a folder run), then cuts each instance's window (pack.window_geometry) and, for the test
split, the GT-box crops `evaluate` runs on and what its BOP scores read (GT, camera, depth, meshes).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from matting_render import bop
from matting_render.errors import InputError

from . import pack as P
from .config import RGB_CODECS, Config


def _objects(ds, root, obj_ids, steps) -> tuple[dict, dict]:
    """(arrays, meta part) of the objects: surface samples, region centres, box, mesh, symmetries per step; the
    models_info entries and names as the dataset has them."""
    from .metrics import symmetry_transformations

    arrays = {}
    for j, o in enumerate(obj_ids):
        m = ds.models[o]
        mesh = bop.read_model(root, o)
        v = np.asarray(mesh.vertices, np.float64)
        v32 = v.astype(np.float32)
        arrays.update({f"obj{j}_points": m.points, f"obj{j}_fps": m.fps, f"obj{j}_xyz_min": m.xyz_min,
                       f"obj{j}_xyz_size": m.xyz_size, f"obj{j}_vertices": v32 if np.array_equal(v32, v) else v,
                       f"obj{j}_faces": np.asarray(mesh.faces, np.int32)})
        for k, step in enumerate(steps):
            syms = symmetry_transformations(m, step)
            arrays[f"obj{j}_sym{k}_R"] = np.stack([np.asarray(s["R"], np.float64) for s in syms])
            arrays[f"obj{j}_sym{k}_t"] = np.stack([np.asarray(s["t"], np.float64).reshape(3) for s in syms])
    infos, names = bop.read_models_info(root), bop.object_names(root)
    return arrays, {"models_info": {o: bop.model_info(infos, o, root) for o in obj_ids},
                    "obj_names": {o: names[o] for o in obj_ids if o in names}}


def _training_windows(ds, codec: str, progress: bool) -> dict:
    """The arrays of every training instance's window (records, RGB bytes, maps)."""
    from matting_render.progress import bar

    cfg = ds.cfg
    rows, rgb, parts = [], [], {k: [] for k in ("bits", "flow", "rho", "xyz", "regions")}
    for i in bar(range(len(ds)), progress, desc="pack train", unit="inst"):
        fr = dict(ds.load_frame(i))
        rec = ds.record(i, fr)
        fr["rgb"] = np.round(fr["rgb"] * 255).astype(np.uint8)          # the renders' 8 bits
        scale, offset, size = P.window_geometry(rec.bbox, rec.image_wh, cfg.input_res, cfg.pad_scale,
                                                cfg.dzi_scale, cfg.dzi_shift)
        win = P.cut_window(fr, scale, offset, size)
        rows.append(P.record_row(dataclasses.replace(rec, frame_scale=scale, frame_offset=offset), size[::-1]))
        rgb.append(np.frombuffer(P.encode_rgb(win["rgb"], codec), np.uint8))
        parts["bits"].append((win["mask"].astype(np.uint8) | (win["valid"].astype(np.uint8) << 1)).ravel())
        parts["regions"].append(P.window_regions(win, ds.models[rec.obj_id]).ravel())
        for k in ("flow", "rho", "xyz"):
            parts[k].append(win[k].astype(np.float16).ravel())
    out = {"train_records": np.stack(rows), "train_rgb": np.concatenate(rgb),
           "train_rgb_ends": P.ends_of([len(b) for b in rgb])}
    out.update({f"train_{k}": np.concatenate(v) for k, v in parts.items()})
    return out


def _test_part(root, split: str, cfg: Config, obj_ids, codec: str, targets_filename: str) -> tuple[dict, dict]:
    """(arrays, meta) of the test split: a window per GT-box crop `evaluate` runs, and per target image what the
    BOP scores read (GT, gt_info, K, width, depth)."""
    from matting_render.io import read_image

    from .boxes import target_boxes
    from .scoring import image_view, image_width, load_targets

    scenes = bop.read_split(root, split)
    targets, source = load_targets(root, split, scenes, targets_filename)
    jobs, boxes = target_boxes(root, scenes, targets, set(obj_ids))
    camera = bop.read_camera(root)
    rows, rgb, job_ids, images, depth = [], [], [], [], []
    for (scene_id, im_id) in sorted({(t["scene_id"], t["im_id"]) for t in targets}):
        sc = scenes[scene_id]
        image = image_view(sc, im_id, {}, camera, image_width(camera), False, -1.0)
        p = bop.image_path(sc.dir, "depth", im_id)
        depth.append(np.fromfile(p, np.uint8) if p.is_file() else np.zeros(0, np.uint8))
        images.append({"scene_id": scene_id, "im_id": im_id, "gts": sc.gt[im_id], "gt_info": sc.gt_info.get(im_id, []),
                       "K": image.K.reshape(-1).tolist(), "width": image.width,
                       "depth_scale": bop.depth_scale(sc, im_id, camera)})
        full = read_image(bop.image_path(sc.dir, "rgb", im_id)) if jobs.get((scene_id, im_id)) else None
        for obj_id, box, _ in jobs.get((scene_id, im_id), []):
            H, W = full.shape[:2]
            scale, offset, size = P.window_geometry(box, (W, H), cfg.data.input_res, cfg.data.pad_scale)
            rec = P.CropRecord(obj_id, np.eye(3), np.zeros(3), image.K, np.asarray(box, np.float64), (W, H), True,
                               scale, offset)
            rows.append(P.record_row(rec, size[::-1]))
            rgb.append(np.frombuffer(P.encode_rgb(P.cut_window({"rgb": full}, scale, offset, size)["rgb"], codec),
                                     np.uint8))
            job_ids.append((scene_id, im_id))
    arrays = {"test_records": np.stack(rows) if rows else np.zeros((0, P.N_COLS)),
              "test_jobs": np.asarray(job_ids, np.int64).reshape(-1, 2),
              "test_rgb": np.concatenate(rgb) if rgb else np.zeros(0, np.uint8),
              "test_rgb_ends": P.ends_of([len(b) for b in rgb]),
              "test_depth": np.concatenate(depth) if depth else np.zeros(0, np.uint8),
              "test_depth_ends": P.ends_of([len(d) for d in depth])}
    meta = {"split": split, "n": len(rows), "targets": targets, "targets_source": source, "boxes": boxes,
            "images": images, "image_width": image_width(camera)}
    return arrays, meta


def write_pack(root, cfg: Config, out, obj_specs=(), test_split: str = "test", codec: str = "png",
               targets_filename: str = bop.TARGETS_FILE, progress: bool = True) -> dict:
    """Pack DATASET/<cfg.data.split> (training windows) and DATASET/<test_split> (test crops; "" for none) into
    `out`; returns the meta written."""
    from matting_render.io import write_npz

    from .data import BOPMatteDataset
    from .metrics import MAX_SYM_DISC_STEP
    from .model import input_normalisation
    from .report import jsonable

    if codec not in RGB_CODECS:
        raise InputError("--rgb", f"unknown codec {codec!r} (one of {', '.join(RGB_CODECS)})")
    if cfg.model.n_regions > 255:
        raise InputError("model.n_regions", f"{cfg.model.n_regions}: a pack stores region labels as uint8 (<= 255)")
    root = Path(root)
    obj_ids = bop.resolve_obj_ids(root, obj_specs)
    data_cfg = dataclasses.replace(cfg.data, augment=False, cache=False)
    ds = BOPMatteDataset(root, obj_ids, data_cfg, cfg.model.n_regions, input_normalisation(cfg.model))
    steps = sorted({float(cfg.loss.max_sym_disc_step), float(MAX_SYM_DISC_STEP)})
    arrays, objects = _objects(ds, root, obj_ids, steps)
    arrays.update(_training_windows(ds, codec, progress))
    test_arrays, test_meta = (_test_part(root, test_split, cfg, obj_ids, codec, targets_filename) if test_split
                              else ({}, {"split": "", "n": 0}))
    arrays.update(test_arrays)
    meta = {"dataset": root.name, "config": cfg.to_dict(), "obj_ids": obj_ids, "objects": objects,
            "sym_steps": steps, "rgb": codec, "train": {"split": cfg.data.split, "n": len(ds)}, "test": test_meta}
    arrays["format"] = np.array(P.FORMAT)
    arrays["meta"] = np.frombuffer(json.dumps(jsonable(meta)).encode(), np.uint8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_npz(out, arrays)   # a full disk is one line, no temporary left
    return meta
