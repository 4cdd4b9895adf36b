"""Seconds per view with every output (RGB, depth, masks, xyz, matte) at TOD and Trans32K-6D resolution, with the
time per stage, for the current recipe and the one before it in the same run: for screen scenes the recipe before
issue 13 (one render per calibration frame, rho at a fixed sample count), for tabletop scenes (issue 14: 3 glass
objects, 3 distractors and their mattes per image) the RGB at 32 samples with the high-quality denoiser.
Writes a table and bench/results/render_dataset.json (`--no-before`: the current recipe only); the file keeps the
rows of configs and recipes not run this time.
Targets on 2 cores: >= 1200 views an hour at TOD resolution, >= 400 for TOD tabletop images.

    .venv/bin/python bench/render_dataset.py [--views 16] [--configs tod,trans32k6d,tod_tabletop] [--workers 1,2]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from matting_render.config import load_config  # noqa: E402
from matting_render.dataset.writer import render_dataset  # noqa: E402
from matting_render.io import write_json  # noqa: E402
from matting_render.render.devices import DEVICE_CHOICES, choose_device_or_exit  # noqa: E402

# Before issue 13: one render per calibration frame, rho from the Glass BSDF alone at the configs' 32 samples.
# Tabletop before issue 14's speed work: 32 RGB samples, the high-quality denoiser.
RECIPES = {"screen": {"before issue 13": {"stack_frames": False, "rho_estimator": "glass",
                                          "rho_noise_threshold": 0.0, "rho_samples": 32}, "now": {}},
           "tabletop": {"32 spp, high denoiser": {"rgb_samples": 32, "denoise_quality": "high"}, "now": {}}}
TARGETS = {"tod": 1200, "tod_tabletop": 400}


def bench_config(name: str, views: int, recipe: dict):
    cfg = load_config(REPO / "configs" / "datasets" / f"{name}.yaml").with_views(0)
    splits = dict(cfg.splits, train_pbr=dataclasses.replace(cfg.splits["train_pbr"], views=views))
    return dataclasses.replace(cfg, splits=splits, render=dataclasses.replace(cfg.render, **recipe))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16, help="images per run (train_pbr only; tabletop: half)")
    ap.add_argument("--configs", default="tod,trans32k6d,tod_tabletop")
    ap.add_argument("--workers", default="1,2", help="Blender processes at once, each with every core")
    ap.add_argument("--no-before", action="store_true", help="skip the recipe before issue 13")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "render_dataset.json"))
    ap.add_argument("--device", choices=DEVICE_CHOICES, default="auto", help="Cycles device (docs/RENDERING.md)")
    args = ap.parse_args()
    device = choose_device_or_exit(args.device)
    rows = []
    for name in args.configs.split(","):
        kind = load_config(REPO / "configs" / "datasets" / f"{name}.yaml").scene.kind
        views = max(2, args.views // 2) if kind == "tabletop" else args.views
        for recipe, overrides in RECIPES[kind].items():
            if args.no_before and overrides:
                continue
            cfg = bench_config(name, views, overrides)
            for w in (int(x) for x in args.workers.split(",")):
                tmp = Path(tempfile.mkdtemp(prefix=f"bench_{name}_{w}_"))
                try:
                    res = render_dataset(cfg, tmp, workers=w, progress=False, device=device)   # the CLI's chunks
                finally:
                    shutil.rmtree(tmp, ignore_errors=True)
                spv = res["seconds"] / views
                stages = {k: v / views for k, v in sorted(res["stage_s"].items())}
                rows.append({"config": name, "recipe": recipe, "width": cfg.camera.width,
                             "height": cfg.camera.height, "workers": w, "views": views,
                             "seconds": res["seconds"], "seconds_per_view": spv, "views_per_hour": 3600.0 / spv,
                             "stage_seconds_per_view": stages, "rgb_samples": cfg.render.rgb_samples,
                             "rho_samples": cfg.render.matte.rho_samples, "scene": kind,
                             "objects_per_image": cfg.scene.objects_per_image[1],
                             "distractors": cfg.scene.distractors[1], "device": device})
                print(f"{name:13s} {recipe:21s} {cfg.camera.width}x{cfg.camera.height} workers {w}: {spv:6.2f} s/view "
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
    # rows of (config, recipe) pairs not run this time stay as the file had them
    ran = {(r["config"], r["recipe"]) for r in rows}
    if Path(args.out).is_file():
        rows = [r for r in json.loads(Path(args.out).read_text()).get("rows", [])
                if (r["config"], r["recipe"]) not in ran] + rows
    write_json(args.out, {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                          "target_views_per_hour_tod": TARGETS["tod"], "targets_views_per_hour": TARGETS,
                          "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
