"""What `reflow6d evaluate` writes besides the scores: metrics.json and metrics.md (the table), pose overlays."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matting_render import bop
from matting_render.io import read_image, write_json, write_png

from . import metrics as M
from .scoring import gt_pose

# ------------------------------------------------------------------------------------------------- reports


def fmt(x, pct=False) -> str:
    if x is None:
        return "-"
    return f"{100 * x:.1f}" if pct else f"{x:.2f}"


def markdown_table(result: dict, names: dict | None = None) -> str:
    """One row per object, the mean over objects, and the dataset (pooled, as BOP reports it)."""
    names = names or {}
    head = ("| object | targets | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S) 0.02d | 0.05d | 0.1d "
            "| re median (deg) | te median (mm) | keypoint MAE (px) |")
    lines = [f"BOP evaluation of `{result['dataset']}` / {result['split']} (recalls in %).", ""]
    if "boxes" in result:
        lines += [f"Boxes: {result['boxes'].get('description', result['boxes'].get('source'))}.", ""]
    lines += [head, "|" + "---|" * 12]

    def row(label, s):
        a = s["ADD(-S)"]
        return (f"| {label} | {s['n_targets']} | {fmt(s['AR'], 1)} | {fmt(s['AR_VSD'], 1)} | "
                f"{fmt(s['AR_MSSD'], 1)} | {fmt(s['AR_MSPD'], 1)} | {fmt(a['0.02'], 1)} | {fmt(a['0.05'], 1)} | "
                f"{fmt(a['0.1'], 1)} | {fmt(s['re_deg']['median'])} | {fmt(s['te_mm']['median'])} | "
                f"{fmt(s['keypoint_mae_px']['mean'])} |")

    per = result["per_object"]
    for o, s in per.items():
        lines.append(row(f"{o} {names.get(int(o), '')}".strip(), s))

    def mean(key, sub=None):
        vals = [(s[key][sub] if sub else s[key]) for s in per.values()]
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    m = {"n_targets": sum(s["n_targets"] for s in per.values()), "AR": mean("AR"), "AR_VSD": mean("AR_VSD"),
         "AR_MSSD": mean("AR_MSSD"), "AR_MSPD": mean("AR_MSPD"),
         "ADD(-S)": {k: mean("ADD(-S)", k) for k in ("0.02", "0.05", "0.1")},
         "re_deg": {"median": mean("re_deg", "median")}, "te_mm": {"median": mean("te_mm", "median")},
         "keypoint_mae_px": {"mean": mean("keypoint_mae_px", "mean")}}
    lines.append(row("**mean over objects**", m))
    lines.append(row("**all (pooled)**", result))
    return "\n".join(lines) + "\n"


def draw_boxes(rgb: np.ndarray, K, boxes: list[tuple]) -> np.ndarray:
    """Draw projected 3D boxes on a copy of an RGB image: boxes = [(corners (8, 3) mm, R, t, (r, g, b))]."""
    import cv2

    img = np.ascontiguousarray(rgb[..., :3].copy() if rgb.ndim == 3 else np.repeat(rgb[..., None], 3, -1))
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) / max(float(img.max()), 1e-9) * 255, 0, 255).astype(np.uint8)
    for corners, R, t, color in boxes:
        if (M.transform_pts(corners, R, t)[:, 2] <= 0).any():
            continue
        uv = M.project_pts(corners, K, R, t)
        # cv2 draws on integer pixel centres with `shift` sub-pixel bits: pixel centre (0, 0) is our (0.0, 0.0).
        q = np.round(uv * 16).astype(np.int64)
        for a, b in M.BOX_EDGES:
            cv2.line(img, tuple(map(int, q[a])), tuple(map(int, q[b])), color, 1, cv2.LINE_AA, shift=4)
    return img


GREEN, BLUE = (0, 255, 0), (0, 0, 255)


def write_overlays(dataset_dir, split, scenes, estimates, models_info, out_dir, max_images: int = 20) -> list:
    """PNG per image (at most max_images): GT 3D boxes green, estimated boxes blue."""
    by_image: dict = {}
    for e in estimates:
        by_image.setdefault((e["scene_id"], e["im_id"]), []).append(e)
    written = []
    for (scene_id, im_id), ests in sorted(by_image.items())[:max_images]:
        sc = scenes[scene_id]
        rgb = read_image(bop.image_path(sc.dir, "rgb", im_id))
        K = sc.K(im_id)
        boxes = []
        objs = {e["obj_id"] for e in ests}
        for gt in sc.gt[im_id]:
            if gt["obj_id"] in objs:
                boxes.append((M.box_corners(models_info[gt["obj_id"]]), *gt_pose(gt), GREEN))
        for e in ests:
            boxes.append((M.box_corners(models_info[e["obj_id"]]), e["R"], e["t"], BLUE))
        p = Path(out_dir) / f"{scene_id:06d}_{im_id:06d}.png"
        write_png(p, draw_boxes(rgb, K, boxes))
        written.append(p)
    return written


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_reports(result: dict, out_dir, names=None) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    write_json(out_dir / "metrics.json", jsonable(result))
    md = out_dir / "metrics.md"
    from matting_render.io import atomic_target

    with atomic_target(md) as tmp:
        tmp.write_text(markdown_table(result, names))
    return out_dir / "metrics.json", md
