"""The 2D boxes `reflow6d evaluate` crops on: GT visible boxes, a BOP detections file, or GT boxes jittered like a
detector's (--box-noise), and the table that compares them."""
from __future__ import annotations

import numpy as np

from matting_render import bop
from matting_render.errors import InputError
from matting_render.io import read_json

from .report import fmt

# ------------------------------------------------------------------------------------------------- detections


def load_detections(path) -> list[dict]:
    """BOP detections JSON (list of {scene_id, image_id|im_id, category_id|obj_id, bbox [x, y, w, h], score})."""
    data = read_json(path)
    if isinstance(data, dict):
        data = data.get("detections", data.get("annotations", []))
    if not isinstance(data, list):
        raise InputError(path, "expected a list of detections (or {\"detections\": [...]})")
    out = []
    for i, d in enumerate(data):
        if not isinstance(d, dict):
            raise InputError(path, f"detection {i} is not an object with image_id, category_id, bbox")
        try:
            out.append({"scene_id": int(d.get("scene_id", 0)), "im_id": int(d.get("image_id", d.get("im_id"))),
                        "obj_id": int(d.get("category_id", d.get("obj_id"))),
                        "bbox": [float(x) for x in d["bbox"]][:4], "score": float(d.get("score", 1.0))})
        except (KeyError, TypeError, ValueError):
            raise InputError(path, f"detection {i} lacks image_id / category_id / bbox") from None
    return out


# ------------------------------------------------------------------------------------------------- boxes
GT_BOXES = "GT visible boxes (scene_gt_info bbox_visib)"


def clip_box(box, width: int, height: int) -> list[float] | None:
    """The part of a box (x, y, w, h: pixels x .. x + w - 1) inside a width x height image; None when empty."""
    x, y, w, h = (float(v) for v in box)
    x0, y0, x1, y1 = max(x, 0.0), max(y, 0.0), min(x + w, float(width)), min(y + h, float(height))
    return [x0, y0, x1 - x0, y1 - y0] if x1 > x0 and y1 > y0 else None


def box_iou(a, b) -> float:
    """Intersection over union of two boxes (x, y, w, h)."""
    inter = clip_box([a[0] - b[0], a[1] - b[1], a[2], a[3]], b[2], b[3])   # a in b's frame, cut to b
    i = inter[2] * inter[3] if inter else 0.0
    return float(i / (a[2] * a[3] + b[2] * b[3] - i))


def box_draws(seed: int, scene_id: int, im_id: int, gt_index: int) -> np.ndarray:
    """The 4 standard normal draws that jitter one GT instance's box: seeded by the instance, so a seed gives the
    same boxes whatever else is evaluated, and every noise level scales the same draws."""
    return np.random.default_rng([seed, scene_id, im_id, gt_index]).standard_normal(4)


def jitter_box(box, sigma: float, z) -> list[float]:
    """A box as a detector might give it: its centre shifted by sigma * z[0], sigma * z[1] times its width,
    height, and width, height scaled by exp(sigma * z[2]), exp(sigma * z[3]). sigma 0: the box as it is."""
    from .data import box_center

    if sigma == 0:
        return [float(v) for v in box]
    x, y, w, h = (float(v) for v in box)
    c = box_center(box) + sigma * np.asarray(z[:2], np.float64) * [w, h]
    w2, h2 = w * float(np.exp(sigma * z[2])), h * float(np.exp(sigma * z[3]))
    return [float(c[0]) - (w2 - 1) / 2, float(c[1]) - (h2 - 1) / 2, w2, h2]


def _gt_boxes(sc: bop.Scene, im_id: int, objs) -> list[tuple[int, int, list]]:
    """(gt index, obj_id, bbox_visib) of the image's GT instances of `objs` that have a visible box."""
    gts, infos = sc.gt[im_id], sc.gt_info.get(im_id, [])
    out = []
    for g, gt in enumerate(gts):
        bb = infos[g].get("bbox_visib", [-1, -1, -1, -1]) if g < len(infos) else [-1, -1, -1, -1]
        if gt["obj_id"] in objs and bb[2] > 0 and bb[3] > 0:
            out.append((g, gt["obj_id"], bb))
    return out


def box_description(noise: float, seed: int) -> str:
    if not noise:
        return GT_BOXES
    return (f"GT visible boxes jittered like a detector's: centre + N(0, {noise:g}) x box size per axis, sides x "
            f"exp(N(0, {noise:g})), seed {seed}, clipped to the image")


def target_boxes(root, scenes, targets, known, detections=None, noise: float = 0.0,
                 seed: int = 0) -> tuple[dict, dict]:
    """The boxes to run the network on: ({(scene_id, im_id): [(obj_id, box, detection score or None)]}, their
    record for metrics.json). Boxes of the target objects the predictor knows (`known`): the given detections,
    else the GT visible boxes, jittered by `noise` (jitter_box, box_draws) and clipped to the image; a jittered box
    left empty is dropped (a missed detection: its target counts as missing)."""
    objs_of: dict = {}
    for t in targets:
        objs_of.setdefault((t["scene_id"], t["im_id"]), set()).add(t["obj_id"])
    jobs: dict = {}
    if detections is not None:
        for d in detections:
            if d["obj_id"] in objs_of.get((d["scene_id"], d["im_id"]), ()) and d["obj_id"] in known:
                jobs.setdefault((d["scene_id"], d["im_id"]), []).append((d["obj_id"], d["bbox"], d["score"]))
        return jobs, {"source": "detections", "n_boxes": sum(map(len, jobs.values()))}
    sizes, ious, dropped = {}, [], 0
    for (scene_id, im_id), objs in sorted(objs_of.items()):
        sc = scenes[scene_id]
        for g, obj_id, bb in _gt_boxes(sc, im_id, objs & set(known)):
            box = [float(v) for v in bb]
            if noise:
                if scene_id not in sizes:
                    sizes[scene_id] = bop.image_size(root, sc)
                box = clip_box(jitter_box(bb, noise, box_draws(seed, scene_id, im_id, g)), *sizes[scene_id])
                if box is None:
                    dropped += 1
                    continue
                ious.append(box_iou(box, bb))
            jobs.setdefault((scene_id, im_id), []).append((obj_id, box, None))
    record = {"source": "gt_noisy" if noise else "gt", "description": box_description(noise, seed),
              "noise": float(noise), "seed": int(seed) if noise else None,
              "n_boxes": sum(map(len, jobs.values())), "n_dropped": dropped,
              "mean_iou_with_gt": float(np.mean(ious)) if ious else (None if noise else 1.0)}
    return jobs, record


def check_box_noise(detections, noises) -> None:
    if detections and any(noises):
        raise InputError("--box-noise", "jitters the GT boxes; with --detections the detector's boxes are used "
                                        "as they are (give one or the other)")


def box_folder(noise: float) -> str:
    """Subfolder of OUT for one --box-noise value when several are given."""
    return "gt_boxes" if not noise else f"box_noise_{noise:g}"


def box_comparison(rows: list[tuple[float, dict]]) -> str:
    """boxes.md: one row per --box-noise value [(noise, metrics)], pooled numbers (recalls in %)."""
    lines = ["Box settings compared (pooled over the dataset, recalls in %).", "",
             "| boxes | folder | boxes run | dropped | mean IoU with GT | AR | AR_MSSD | AR_MSPD | ADD(-S) 0.1d |",
             "|" + "---|" * 9]
    for noise, m in rows:
        b = m["boxes"]
        label = f"noise {noise:g}, seed {b['seed']}" if noise else "GT"
        lines.append(f"| {label} | {box_folder(noise)}/ | "
                     f"{b['n_boxes']} | {b['n_dropped']} | {fmt(b['mean_iou_with_gt'])} | {fmt(m['AR'], 1)} | "
                     f"{fmt(m['AR_MSSD'], 1)} | {fmt(m['AR_MSPD'], 1)} | {fmt(m['ADD(-S)']['0.1'], 1)} |")
    return "\n".join(lines) + "\n"
