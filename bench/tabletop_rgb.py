"""The tabletop RGB recipe (issue 14): seconds and PSNR of one TOD tabletop image's RGB at several sample counts and
denoiser qualities, against a 256-sample render of the same scene. PSNR on sRGB over the whole image and over the
glass pixels (where the noise is). Writes a table and bench/results/tabletop_rgb.json.

    .venv/bin/python bench/tabletop_rgb.py [--config configs/datasets/tod_tabletop.yaml] [--image 0] [--reference 256]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from matting_render.backgrounds import linear_to_srgb  # noqa: E402
from matting_render.config import load_config  # noqa: E402
from matting_render.dataset import models as mdl  # noqa: E402
from matting_render.dataset.work import Task  # noqa: E402
from matting_render.dataset.writer import Renderer  # noqa: E402
from matting_render.io import write_json  # noqa: E402
from matting_render.render.jobs import run_blender_script  # noqa: E402

RECIPES = [(32, True, "high"), (16, True, "high"), (8, False, "high"), (16, True, "fast"), (8, True, "fast"),
           (4, True, "fast")]


def render_rgb(image, work: Path, samples: int, denoise: bool, quality: str) -> tuple[dict, float]:
    img = dataclasses.replace(image, out_dir=str(work / f"rgb_{samples}_{denoise}_{quality}"), rgb_samples=samples,
                              denoise=denoise, denoise_quality=quality)
    res = run_blender_script("render_scene.py", {"images": [dataclasses.asdict(img)]}, work_dir=work / "jobs")
    return dict(np.load(Path(img.out_dir) / "raw.npz")), res["images"][0]["stage_s"]["rgb"]


def psnr(a, b, where=None) -> float:
    d = (linear_to_srgb(np.clip(a, 0, 1)) - linear_to_srgb(np.clip(b, 0, 1))) ** 2
    return float(10 * np.log10(1.0 / (d[where] if where is not None else d).mean()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "datasets" / "tod_tabletop.yaml"))
    ap.add_argument("--image", type=int, default=0, help="train_pbr image id of the scene")
    ap.add_argument("--reference", type=int, default=256, help="samples of the reference render")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "tabletop_rgb.json"))
    args = ap.parse_args()
    cfg = load_config(args.config)
    with tempfile.TemporaryDirectory(prefix="tabletop_rgb_") as tmp:
        tmp = Path(tmp)
        models = mdl.build_models(cfg)
        mdl.write_models(cfg, tmp / "ds", models)
        renderer = Renderer(cfg, tmp / "ds", models)
        task = Task("train_pbr", args.image)
        work = tmp / "work"
        work.mkdir()
        scene = renderer.sample([task], {task: work})[task]
        image, _ = renderer.jobs(scene, work)
        t0 = time.perf_counter()
        ref, _ = render_rgb(image, tmp, args.reference, True, "high")
        print(f"reference: {args.reference} samples, high denoiser ({time.perf_counter() - t0:.0f} s)", flush=True)
        glass = (ref["index"] > 0) & (ref["index"] < 1000)
        rows = []
        for samples, denoise, quality in RECIPES:
            raw, seconds = render_rgb(image, tmp, samples, denoise, quality)
            rows.append({"samples": samples, "denoiser": quality if denoise else "none", "rgb_seconds": seconds,
                         "psnr_image_db": psnr(raw["rgb"], ref["rgb"]),
                         "psnr_glass_db": psnr(raw["rgb"], ref["rgb"], glass)})
            print(f"{samples:3d} samples, denoiser {rows[-1]['denoiser']:5s}: {seconds:5.1f} s", flush=True)
    print(f"\n{cfg.camera.width}x{cfg.camera.height}, {len(scene.instances)} glass objects, {int(glass.sum())} "
          f"glass px, {os.cpu_count()} cores; PSNR (sRGB) against {args.reference} samples\n")
    print("| samples | denoiser | RGB seconds | PSNR image | PSNR glass |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['samples']} | {r['denoiser']} | {r['rgb_seconds']:.1f} | {r['psnr_image_db']:.1f} dB | "
              f"{r['psnr_glass_db']:.1f} dB |")
    write_json(args.out, {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                          "config": str(args.config), "image": args.image, "reference_samples": args.reference,
                          "glass_px": int(glass.sum()), "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
