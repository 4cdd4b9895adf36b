"""How stock tabletop images look (issue 29): the share of near-black pixels, before and after the surroundings.

  .venv/bin/python bench/scene_look.py [--views 8] [--config tod_tabletop]

Renders `--views` train_pbr images of the stock tabletop config twice through `matting-render render`: as it is
(walls, a floor, bank textures: scene.walls / floor / textures at their defaults) and with the look before issue
29 (no walls, no floor, plain textures), the same seeds. Prints a table and writes bench/results/scene_look.json
and docs/img/tabletop_look.jpg (before on top, after below). Near-black: every channel of the 8-bit sRGB image
below 10; the same share inside the glass objects' visible masks says what the glass shows (dark where its rays
leave into emptiness).
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
OUT_JSON = REPO / "bench" / "results" / "scene_look.json"
OUT_IMG = REPO / "docs" / "img" / "tabletop_look.jpg"
BEFORE = ["scene.walls=false", "scene.floor=false", "scene.textures=plain"]
DARK = 10


def render(config: str, views: int, out: Path, sets: list[str]) -> float:
    args = [sys.executable, "-m", "matting_render.cli", "render", "--config", config, "--out", str(out),
            "--set", f"splits.train_pbr.views={views}", "--set", "splits.test.views=0", "--quiet"]
    for s in sets:
        args += ["--set", s]
    t0 = time.perf_counter()
    r = subprocess.run(args, cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"render failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    return time.perf_counter() - t0


def measure(ds: Path) -> dict:
    from matting_render import bop

    insts = bop.instances(ds, "train_pbr")
    ims = sorted({i.im_id: i for i in insts}.values(), key=lambda i: i.im_id)
    dark, glass_dark, glass_px = [], 0, 0
    rgbs = []
    for first in ims:
        rgb = bop.read_rgb(first)
        rgbs.append(rgb)
        black = (rgb < DARK).all(-1)
        dark.append(float(black.mean()))
        for inst in (i for i in insts if i.im_id == first.im_id):
            visib = bop.read_instance_mask(inst, "mask_visib")
            glass_dark += int((black & visib).sum())
            glass_px += int(visib.sum())
    return {"images": len(ims), "near_black_fraction": float(np.mean(dark)),
            "near_black_per_image": [round(d, 4) for d in dark],
            "glass_near_black_fraction": glass_dark / max(1, glass_px), "rgbs": rgbs}


def montage(rows: list[list[np.ndarray]], path: Path, width: int = 320) -> None:
    import cv2

    tiles = []
    for row in rows:
        small = [cv2.resize(im, (width, int(round(im.shape[0] * width / im.shape[1]))), interpolation=cv2.INTER_AREA)
                 for im in row]
        tiles.append(np.concatenate(small, axis=1))
    img = np.concatenate(tiles, axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 85])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--config", default="tod_tabletop")
    args = ap.parse_args()
    res = {}
    with tempfile.TemporaryDirectory(dir=REPO / "bench") as tmp:
        for name, sets in (("before", BEFORE), ("after", [])):
            seconds = render(args.config, args.views, Path(tmp) / name, sets)
            res[name] = dict(measure(Path(tmp) / name), seconds=seconds)
    montage([res["before"]["rgbs"][:4], res["after"]["rgbs"][:4]], OUT_IMG)
    for r in res.values():
        r.pop("rgbs")
    print("| look | images | near-black pixels | near-black glass pixels | render s |\n|---|---|---|---|---|")
    for name, r in res.items():
        print(f"| {name} | {r['images']} | {100 * r['near_black_fraction']:.1f} % | "
              f"{100 * r['glass_near_black_fraction']:.1f} % | {r['seconds']:.0f} |")
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    OUT_JSON.write_text(json.dumps({"config": args.config, "views": args.views, "dark_below": DARK, **res,
                                    "machine": {"cpus": __import__("os").cpu_count(),
                                                "platform": platform.platform()}}, indent=1) + "\n")
    print(f"wrote {OUT_JSON} and {OUT_IMG}")


if __name__ == "__main__":
    main()
