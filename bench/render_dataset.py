"""Seconds per view with every output (RGB, depth, masks, xyz, matte) at TOD and Trans32K-6D resolution, with the
time per stage, for the current recipe and the one before issue 13 (`--before`: one render per calibration frame,
rho at a fixed sample count) in the same run. Writes a table and bench/results/render_dataset.json.
Target: >= 1200 views an hour at TOD resolution on 2 cores.

    .venv/bin/python bench/render_dataset.py [--views 16] [--configs tod,trans32k6d] [--workers 1,2] [--no-before]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from matting_render.config import load_config  # noqa: E402
from matting_render.dataset import render_dataset  # noqa: E402
from matting_render.io import write_json  # noqa: E402

# Before issue 13: one render per calibration frame, rho from the Glass BSDF alone at the configs' 32 samples.
RECIPES = {"before issue 13": {"stack_frames": False, "rho_estimator": "glass", "rho_noise_threshold": 0.0,
                               "rho_samples": 32}, "now": {}}


def bench_config(name: str, views: int, recipe: dict):
    cfg = load_config(REPO / "configs" / f"{name}.yaml").with_views(0)
    splits = dict(cfg.splits, train_pbr=dataclasses.replace(cfg.splits["train_pbr"], views=views))
    return dataclasses.replace(cfg, splits=splits, render=dataclasses.replace(cfg.render, **recipe))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16, help="images per run (train_pbr only)")
    ap.add_argument("--configs", default="tod,trans32k6d")
    ap.add_argument("--workers", default="1,2", help="Blender processes at once, each with every core")
    ap.add_argument("--no-before", action="store_true", help="skip the recipe before issue 13")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "render_dataset.json"))
    args = ap.parse_args()
    rows = []
    recipes = {k: v for k, v in RECIPES.items() if not (args.no_before and v)}
    for name in args.configs.split(","):
        for recipe, overrides in recipes.items():
            cfg = bench_config(name, args.views, overrides)
            for w in (int(x) for x in args.workers.split(",")):
                tmp = Path(tempfile.mkdtemp(prefix=f"bench_{name}_{w}_"))
                try:
                    res = render_dataset(cfg, tmp, workers=w, progress=False)   # the CLI's chunks
                finally:
                    shutil.rmtree(tmp, ignore_errors=True)
                spv = res["seconds"] / args.views
                stages = {k: v / args.views for k, v in sorted(res["stage_s"].items())}
                rows.append({"config": name, "recipe": recipe, "width": cfg.camera.width,
                             "height": cfg.camera.height, "workers": w, "views": args.views,
                             "seconds": res["seconds"], "seconds_per_view": spv, "views_per_hour": 3600.0 / spv,
                             "stage_seconds_per_view": stages, "rgb_samples": cfg.render.rgb_samples,
                             "rho_samples": cfg.render.rho_samples})
                print(f"{name:11s} {recipe:16s} {cfg.camera.width}x{cfg.camera.height} workers {w}: {spv:6.2f} s/view "
                      f"({3600 / spv:6.0f} views/h)", flush=True)
    print("\n| config | recipe | resolution | workers | s / view | views / hour |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['config']} | {r['recipe']} | {r['width']}x{r['height']} | {r['workers']} | "
              f"{r['seconds_per_view']:.2f} | {r['views_per_hour']:.0f} |")
    stages = sorted({k for r in rows for k in r["stage_seconds_per_view"]})
    print("\nseconds per view and stage (summed over the workers: with 2 they overlap, so the sum exceeds the wall "
          "time)\n")
    print("| stage | " + " | ".join(f"{r['config']} {r['recipe']}" for r in rows) + " |")
    print("| --- |" + " --- |" * len(rows))
    for k in stages:
        print(f"| {k} | " + " | ".join(f"{r['stage_seconds_per_view'].get(k, 0.0):.3f}" for r in rows) + " |")
    write_json(args.out, {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                          "target_views_per_hour_tod": 1200, "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
