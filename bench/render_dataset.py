"""Seconds per view (every output: RGB, depth, masks, xyz, matte) at TOD and Trans32K-6D resolution, with 1 and 2
workers. Writes a table and bench/results/render_dataset.json. Target: >= 600 views an hour at TOD resolution.

    .venv/bin/python bench/render_dataset.py [--views 4] [--configs tod,trans32k6d] [--workers 1,2]
"""
from __future__ import annotations

import argparse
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=4, help="images per run (train_pbr only)")
    ap.add_argument("--configs", default="tod,trans32k6d")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "render_dataset.json"))
    args = ap.parse_args()
    rows = []
    for name in args.configs.split(","):
        cfg = load_config(REPO / "configs" / f"{name}.yaml")
        cfg = cfg.with_views(0)
        cfg = type(cfg)(**{**cfg.__dict__, "splits": {"train_pbr": type(cfg.splits["train_pbr"])(
            args.views, cfg.splits["train_pbr"].seed)}})
        for w in (int(x) for x in args.workers.split(",")):
            tmp = Path(tempfile.mkdtemp(prefix=f"bench_{name}_{w}_"))
            try:
                chunk = max(1, args.views // w)   # one Blender pair per worker
                res = render_dataset(cfg, tmp, workers=w, chunk=chunk, progress=True)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
            spv = res["seconds"] / args.views
            rows.append({"config": name, "width": cfg.camera.width, "height": cfg.camera.height, "workers": w,
                         "views": args.views, "seconds": res["seconds"], "seconds_per_view": spv,
                         "views_per_hour": 3600.0 / spv, "rgb_samples": cfg.render.rgb_samples,
                         "rho_samples": cfg.render.rho_samples})
            print(f"{name:11s} {cfg.camera.width}x{cfg.camera.height} workers {w}: {spv:6.2f} s/view "
                  f"({3600 / spv:6.0f} views/h)", flush=True)
    print("\n| config | resolution | workers | s / view | views / hour |\n| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['config']} | {r['width']}x{r['height']} | {r['workers']} | {r['seconds_per_view']:.2f} | "
              f"{r['views_per_hour']:.0f} |")
    write_json(args.out, {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                          "target_views_per_hour_tod": 600, "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
