"""`reflow6d predict`'s work (the command is in reflow6d.commands): 6D poses of the boxed objects in one RGB image,
as a JSON file and an overlay PNG."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from matting_render import bop
from matting_render.bop_checks import check_K
from matting_render.errors import InputError
from matting_render.io import read_image, read_json, write_json, write_png

from . import metrics as M

MIN_BOX_PX = 4     # a box must overlap the image by at least this many pixels each way


def read_camera(path) -> np.ndarray:
    """K (3x3) from a BOP camera.json (fx, fy, cx, cy) or a {"cam_K": [9 floats]} file."""
    cam = read_json(path)
    if isinstance(cam, dict) and "cam_K" in cam:
        return check_K(cam["cam_K"], path)   # finite, fx, fy > 0: a singular K is one line
    if isinstance(cam, dict) and {"fx", "fy", "cx", "cy"} <= set(cam):
        return check_K([cam["fx"], 0.0, cam["cx"], 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 1.0], path)
    raise InputError(path, "expected a BOP camera.json (fx, fy, cx, cy) or {\"cam_K\": [9 numbers]}")


def parse_bbox(text: str) -> list[float]:
    try:
        box = [float(x) for x in text.split(",")]
    except ValueError:
        box = []
    if len(box) != 4 or not all(map(math.isfinite, box)) or box[2] <= 0 or box[3] <= 0:
        raise InputError("--bbox", f"expected x,y,w,h with w, h > 0, got {text!r}")
    return box


def check_box(box, width: int, height: int, where) -> None:
    """Refuse a box outside the image, or overlapping it by under MIN_BOX_PX pixels either way (the network would
    see padding only and still return a pose): one InputError naming `where` (--bbox, the detections file)."""
    from .boxes import clip_box

    inside = clip_box(box, width, height)
    shown = ",".join(f"{float(v):g}" for v in box)
    if inside is None:
        raise InputError(where, f"box {shown} lies outside the {width}x{height} image")
    if min(inside[2], inside[3]) < MIN_BOX_PX:
        raise InputError(where, f"box {shown} overlaps the {width}x{height} image by only {inside[2]:g}x"
                                f"{inside[3]:g} px (at least {MIN_BOX_PX} px each way needed)")


def resolve_obj(spec, obj_ids, names: dict) -> int | None:
    """--obj (an id, 'obj_000003' or a name the checkpoint stores) -> one of the checkpoint's obj_ids; None: none
    given."""
    from matting_render.bop import resolve_object

    return None if spec is None else resolve_object(spec, obj_ids, names, "--obj")


def _jobs(bbox, detections, obj, predictor_objs) -> list[tuple[int, list, float | None]]:
    if (bbox is None) == (detections is None):
        raise InputError("--bbox/--detections", "give exactly one of --bbox or --detections")
    if bbox is not None:
        if obj is None:
            if len(predictor_objs) != 1:
                raise InputError("--obj", f"needed with --bbox: the checkpoint has objects {predictor_objs}")
            obj = predictor_objs[0]
        return [(int(obj), parse_bbox(bbox), None)]
    from .boxes import load_detections

    dets = load_detections(detections)
    images = {(d["scene_id"], d["im_id"]) for d in dets}
    if len(images) > 1:
        raise InputError(detections, f"holds detections of {len(images)} images; keep the ones of this image")
    jobs = [(d["obj_id"], d["bbox"], d["score"]) for d in dets
            if (obj is None or d["obj_id"] == obj) and d["obj_id"] in predictor_objs]
    if not jobs:
        raise InputError(detections, f"no detection of the checkpoint's objects {predictor_objs}")
    return jobs


def predict_image(checkpoint, image, camera, bbox, detections, obj, models_info, out, device="cpu",
                  runtime="auto") -> tuple[Path, int, Path]:
    """6D poses (R, t in mm, OpenCV camera) of each boxed object in one RGB image (`reflow6d predict`): writes
    OUT/poses.json and OUT/overlay.png; returns (poses.json, number of poses, overlay.png)."""
    from .infer import Predictor
    from .report import BLUE, draw_boxes

    K = read_camera(camera)
    rgb = read_image(image)
    if rgb.ndim != 3:
        raise InputError(image, "expected a colour image")
    if rgb.dtype != np.uint8:
        rgb = np.clip(rgb.astype(np.float64) / (65535.0 if rgb.dtype == np.uint16 else 1.0) * 255, 0, 255)
        rgb = rgb.astype(np.uint8)
    info = bop.read_int_keyed(models_info) if models_info else {}
    predictor = Predictor.from_checkpoint(checkpoint, device=device, runtime=runtime)
    if models_info:
        predictor.check_objects(info, models_info)
    obj = resolve_obj(obj, predictor.obj_ids, getattr(predictor, "objects", {}).get("obj_names", {}))
    jobs = _jobs(bbox, detections, obj, [int(o) for o in predictor.obj_ids])
    for _, box, _ in jobs:
        check_box(box, rgb.shape[1], rgb.shape[0], "--bbox" if bbox is not None else detections)
    outs = predictor.predict(rgb, K, [tuple(j[1]) for j in jobs], [j[0] for j in jobs])

    poses, boxes = [], []
    for (obj_id, box, det_score), o in zip(jobs, outs):
        R, t = np.asarray(o["R"], np.float64).reshape(3, 3), np.asarray(o["t"], np.float64).reshape(3)
        poses.append({"obj_id": obj_id, "bbox": list(box), "R": R.ravel().tolist(), "t": t.tolist(),
                      "score": float(o.get("score", 1.0)), "detection_score": det_score,
                      "time": float(o.get("time", -1.0))})
        if obj_id in info:
            boxes.append((M.box_corners(info[obj_id]), R, t, BLUE))
    img = draw_boxes(rgb, K, boxes)
    if not boxes:
        img = draw_axes(img, K, [(np.asarray(p["R"]).reshape(3, 3), np.asarray(p["t"])) for p in poses])
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "poses.json", {"image": str(image), "cam_K": K.ravel().tolist(), "units": "mm",
                                    "convention": "x_cam = R x_model + t, OpenCV camera, R row-major",
                                    "poses": poses})
    write_png(out / "overlay.png", img)
    return out / "poses.json", len(poses), out / "overlay.png"


def draw_axes(img, K, poses, length: float = 30.0):
    """Model x, y, z axes (red, green, blue; `length` mm) at each pose, when no 3D box is known."""
    import cv2

    img = img.copy()
    for R, t in poses:
        pts = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], np.float64)
        if (M.transform_pts(pts, R, t)[:, 2] <= 0).any():
            continue
        q = np.round(M.project_pts(pts, K, R, t) * 16).astype(np.int64)
        for i, col in ((1, (255, 0, 0)), (2, (0, 255, 0)), (3, (0, 0, 255))):
            cv2.line(img, tuple(map(int, q[0])), tuple(map(int, q[i])), col, 1, cv2.LINE_AA, shift=4)
    return img
