"""Read a rendered dataset with the BOP toolkit's own loaders (bop_toolkit_lib.inout) and check its visibility
numbers against the mask files: px_count_visib is the mask_visib pixel count, visib_fract is px_count_visib /
px_count_all exactly (calc_gt_info's formula), px_count_all is the amodal mask's count for objects inside the
frame (more for truncated ones: BOP counts the silhouette on a canvas 3x the image). Prints a table, writes JSON.

The BOP toolkit is not on PyPI: pass a checkout (github.com/thodan/bop_toolkit) and a folder holding its readers'
dependencies (imageio, pypng: `pip install --target DIR pypng imageio`) when the project's venv lacks them.

    .venv/bin/python bench/bop_toolkit_check.py DATASET --bop-toolkit ~/bop_toolkit [--deps DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def check_split(inout, split_dir: Path) -> dict:
    scene_gt = inout.load_scene_gt(split_dir / "scene_gt.json")
    scene_info = inout.load_json(split_dir / "scene_gt_info.json", keys_to_int=True)
    scene_cam = inout.load_scene_camera(split_dir / "scene_camera.json")
    n = {"images": 0, "instances": 0, "visib_count_equal": 0, "visib_fract_exact": 0, "all_count_equal": 0,
         "truncated": 0, "files_read": 0}
    worst = 0.0
    for im_id, gts in scene_gt.items():
        assert scene_cam[im_id]["cam_K"].shape == (3, 3)
        rgb = inout.load_im(split_dir / "rgb" / f"{im_id:06d}.png")
        depth = inout.load_depth(split_dir / "depth" / f"{im_id:06d}.png")
        assert rgb.shape[:2] == depth.shape
        n["images"] += 1
        n["files_read"] += 2
        for k, (gt, info) in enumerate(zip(gts, scene_info[im_id], strict=True)):
            mask = inout.load_im(split_dir / "mask" / f"{im_id:06d}_{k:06d}.png") > 0
            visib = inout.load_im(split_dir / "mask_visib" / f"{im_id:06d}_{k:06d}.png") > 0
            n["files_read"] += 2
            assert gt["cam_R_m2c"].shape == (3, 3) and gt["cam_t_m2c"].shape == (3, 1)
            n["instances"] += 1
            n["visib_count_equal"] += int(info["px_count_visib"] == int(visib.sum()))
            fract = info["px_count_visib"] / float(info["px_count_all"]) if info["px_count_all"] > 0 else 0.0
            n["visib_fract_exact"] += int(info["visib_fract"] == fract)
            worst = max(worst, abs(info["visib_fract"] - visib.sum() / max(1, info["px_count_all"])))
            inside = info["px_count_all"] == int(mask.sum())
            n["all_count_equal"] += int(inside)
            n["truncated"] += int(not inside and info["px_count_all"] > int(mask.sum()))
    n["max_abs_visib_fract_error"] = float(worst)
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--bop-toolkit", type=Path, required=True, help="a bop_toolkit checkout (holds bop_toolkit_lib)")
    ap.add_argument("--deps", type=Path, default=None, help="a folder with imageio / pypng for its readers")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "bop_toolkit_check.json")
    args = ap.parse_args()
    sys.path[:0] = [str(args.bop_toolkit)] + ([str(args.deps)] if args.deps else [])
    from bop_toolkit_lib import inout

    models = sorted((args.dataset / "models").glob("obj_*.ply"))
    models_info = inout.load_json(args.dataset / "models" / "models_info.json", keys_to_int=True)
    for p in models:
        m = inout.load_ply(str(p))
        obj_id = int(p.stem.split("_")[1])
        assert m["pts"].shape[1] == 3 and obj_id in models_info, p
        ext = m["pts"].max(0) - m["pts"].min(0)
        assert np.allclose(ext, [models_info[obj_id][k] for k in ("size_x", "size_y", "size_z")], atol=1e-3), p
    inout.load_json(args.dataset / "camera.json")
    rows = {}
    for split_dir in sorted(p.parent for p in args.dataset.glob("*/000000/scene_gt.json")):
        rows[split_dir.parent.name] = check_split(inout, split_dir)
    print(f"bop_toolkit_lib.inout read {len(models)} models (load_ply) and models_info.json; per split:\n")
    keys = list(next(iter(rows.values())))
    print("| split | " + " | ".join(keys) + " |")
    print("| --- |" + " --- |" * len(keys))
    for split, r in rows.items():
        print(f"| {split} | " + " | ".join(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys)
              + " |")
    ok = all(r["visib_count_equal"] == r["instances"] == r["visib_fract_exact"] and
             r["all_count_equal"] + r["truncated"] == r["instances"] for r in rows.values())
    print("\nall checks hold" if ok else "\nFAILED: see the counts above")
    args.out.write_text(json.dumps({"dataset": str(args.dataset), "models": len(models), "splits": rows, "ok": ok},
                                   indent=2) + "\n")
    print(f"wrote {args.out}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
