"""Decode speed: the decoder as committed at BEFORE and as it is now, on the same frames, in one process.

In-memory frames are synthesised with the project's own patterns (`matting_render.graycode`: manifest, pattern_1d)
behind a glass-sphere-like object: inside a disc the view is inverted and dimmed, its rim misses the screen (black),
outside it the screen is seen directly; pixel p shows the texel under p + flow (nearest texel, as the renders'
pixel-centre filter does). Exact frames stand for renders; `noisy` rows add a Gaussian blur (px), noise (sigma,
white = 1) and 8-bit quantisation, as photos would (the noise-aware path). Layouts: the renders' (packed, subpixel
4, margin 64: matting_render.render.MatteView), one pattern per frame at subpixel 4 and at subpixel 1 (the monitor
layout of `matting-render patterns`).

File reading is timed apart: the same frames written as Blender writes them (uncompressed float32 multilayer EXR,
Combined RGBA + Object Index), then load_frame_folder (read s) against decode_folder before and after; `--folder`
adds real render folders (bench/render_matte.py, tests/test_render_calibration.py write them).

Each repeat runs both decoders, alternating which goes first; the table gives medians over the repeats and
whether flow, valid, rho and mask come out bit for bit the same.

    .venv/bin/python bench/decode_speed.py [--repeats 7] [--folder DIR ...] [--out bench/results/decode_speed.json]
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from matting_render.io import write_gray_exr, write_json  # noqa: E402
from matting_render.matte import decode as after  # noqa: E402
from matting_render.matte.graycode import CodeSpace, manifest, pattern_1d  # noqa: E402

BEFORE = "e92ef51"   # the last commit before the one-pass decoder
CASES = [  # name, width, height, subpixel, margin, packed, (blur px, noise) or None
    ("render layout (TOD)", 1280, 720, 4, 64, True, None),
    ("one pattern per frame", 1280, 720, 4, 32, False, None),
    ("one pattern per frame, subpixel 1", 1280, 720, 1, 32, False, None),
    ("render layout (render_matte)", 640, 480, 4, 64, True, None),
    ("one pattern per frame", 640, 480, 4, 64, False, None),
    ("noisy, subpixel 1", 1280, 720, 1, 32, False, (0.75, 0.02)),
    ("noisy, subpixel 1", 640, 480, 1, 32, False, (0.75, 0.02)),
]
FOLDER_CASES = (0, 2)   # CASES written as EXR folders for the file-reading table


def before_decoder() -> types.ModuleType:
    """matting_render/decode.py as committed at BEFORE, imported beside the current one (its helpers are today's)."""
    src = subprocess.run(["git", "show", f"{BEFORE}:matting_render/decode.py"], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout
    for old, new in (("errors", "errors"), ("io", "io"), ("graycode", "matte.graycode"),
                     ("manifest", "matte.manifest"), ("flowviz", "matte.flowviz")):   # its modules' places today
        src = src.replace(f"from .{old} import", f"from matting_render.{new} import")
    mod = types.ModuleType("matting_render._decode_before")
    mod.__package__ = "matting_render"
    sys.modules[mod.__name__] = mod
    exec(compile(src, f"{BEFORE}:matting_render/decode.py", "exec"), mod.__dict__)
    return mod


def scene(width: int, height: int):
    """(flow px, sees the screen, attenuation, mask) of a glass-sphere-like disc in the middle of the view."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    cx, cy, radius = width / 2 + 0.3, height / 2 - 0.2, 0.3 * height
    r = np.hypot(u - cx, v - cy)
    mask = r < radius
    flow = np.where(mask[..., None], -1.5 * np.stack([u - cx, v - cy], -1), 0.0)
    sees = ~(mask & (r > 0.9 * radius))   # the rim reflects totally: no screen
    atten = np.where(mask, 0.85, 1.0).astype(np.float32) * sees
    return flow, sees, atten, mask


def synth(cs: CodeSpace, packed: bool, noise, rng) -> tuple[dict, dict, np.ndarray]:
    """A manifest, its frames (file name -> HxWx3 float32) and the object mask."""
    import cv2

    flow, sees, atten, mask = scene(cs.width, cs.height)
    v, u = np.mgrid[0:cs.height, 0:cs.width]
    tx = np.clip(np.rint((u + flow[..., 0] + cs.margin) * cs.subpixel).astype(np.int64), 0, cs.cols - 1)
    ty = np.clip(np.rint((v + flow[..., 1] + cs.margin) * cs.subpixel).astype(np.int64), 0, cs.rows - 1)
    man = manifest(cs, packed, "exr")

    def shot(img):
        if noise is None:
            return img
        blur, sigma = noise
        img = cv2.GaussianBlur(img, (0, 0), blur) + rng.normal(0, sigma, img.shape)
        return (np.rint(np.clip(img, 0, 1) * 255) / 255).astype(np.float32)

    frames = {}
    for fr in man["frames"]:
        img = np.zeros((cs.height, cs.width, 3), np.float32)
        for ch, pat in enumerate(fr["patterns"]):
            vals = pattern_1d(cs, tuple(pat))
            plane = (vals[tx] if pat[0] == "x" else vals[ty]) * atten
            img[..., ch] = plane
            if not packed:
                img[...] = plane[..., None]
        frames[fr["file"]] = shot(img)
    frames["white.exr"] = shot(np.repeat(atten[..., None], 3, -1))
    frames["black.exr"] = shot(np.zeros((cs.height, cs.width, 3), np.float32))
    return man, frames, mask


def identical(a, b) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("flow", "valid", "rho", "mask"))


def interleaved(runs: dict, repeats: int) -> tuple[dict, dict, dict]:
    """Median wall and CPU seconds of each callable (alternating which goes first) and its last result."""
    wall, cpu, out = {k: [] for k in runs}, {k: [] for k in runs}, {}
    for r in range(repeats):
        for k in (list(runs) if r % 2 == 0 else list(runs)[::-1]):
            t0, c0 = time.perf_counter(), time.process_time()
            out[k] = runs[k]()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return ({k: float(np.median(t)) for k, t in wall.items()}, {k: float(np.median(t)) for k, t in cpu.items()},
            out)


def one_pass(man: dict, frames: dict) -> None:
    """What no decoder can skip: every frame read once (luminance, or its channels when packed)."""
    for name in frames:
        frames[name].sum() if man["packed"] else frames[name] @ after.LUMA


def memory_rows(before, repeats: int) -> tuple[list[dict], dict]:
    rows, kept = [], {}
    for i, (name, w, h, sub, margin, packed, noise) in enumerate(CASES):
        cs = CodeSpace(w, h, sub, margin)
        man, frames, mask = synth(cs, packed, noise, np.random.default_rng(i))
        kw = {} if noise else {"mask": mask}   # renders come with a mask frame; photos find it from the code
        t, c, out = interleaved({"before": functools.partial(before.decode, man, frames, **kw),
                                 "after": functools.partial(after.decode, man, frames, **kw),
                                 "one_pass": functools.partial(one_pass, man, frames)}, repeats)
        rows.append({"case": name, "width": w, "height": h, "subpixel": sub, "margin": margin, "packed": packed,
                     "noise": noise, "pattern_frames": len(man["frames"]), "frames": len(frames),
                     "before_s": t["before"], "after_s": t["after"], "one_pass_s": t["one_pass"],
                     "ratio": t["before"] / t["after"], "before_cpu_s": c["before"], "after_cpu_s": c["after"],
                     "cpu_ratio": c["before"] / c["after"], "identical": identical(out["before"], out["after"]),
                     "valid_in_mask": float(out["after"].valid[out["after"].mask].mean())})
        if i in FOLDER_CASES:
            kept[i] = (man, frames, mask)
        print(f"  {name} {w}x{h}: {t['before']:.3f} -> {t['after']:.3f} s", flush=True)
    return rows, kept


def write_blender_folder(folder: Path, man: dict, frames: dict, mask: np.ndarray) -> None:
    """Frames as Blender's multilayer EXRs (blender_scripts/bcommon.render_exr: float32, no compression)."""
    import OpenEXR

    for name, img in frames.items():
        chans = {f"ViewLayer.Combined.{c}": np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}
        chans["ViewLayer.Combined.A"] = np.ones(img.shape[:2], np.float32)
        chans["ViewLayer.Object Index.X"] = mask.astype(np.float32)
        header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {k: OpenEXR.Channel(k, a) for k, a in chans.items()}) as f:
            f.write(str(folder / name))
    write_gray_exr(folder / "mask.exr", mask.astype(np.float32))
    write_gray_exr(folder / "rho.exr", np.where(mask, 0.85, 1.0).astype(np.float32))
    write_json(folder / "manifest.json", dict(man, mask="mask.exr", rho="rho.exr"))


def folder_row(before, name: str, folder: Path, repeats: int) -> dict:
    """decode_folder before and after, and what reading the frames alone takes (load_frame_folder)."""
    t, _, out = interleaved({"read": functools.partial(after.load_frame_folder, folder),
                             "before": functools.partial(before.decode_folder, folder),
                             "after": functools.partial(after.decode_folder, folder)}, repeats)
    x0, y0, x1, y1 = out["read"][0]["roi"]
    return {"folder": name, "roi": f"{x1 - x0}x{y1 - y0}", "files": len(out["read"][1]), "read_s": t["read"],
            "before_s": t["before"], "after_s": t["after"], "identical": identical(out["before"], out["after"])}


def tables(rows: list[dict], frows: list[dict]) -> str:
    lines = ["| case | resolution | frames | before s | after s | ratio | CPU s before / after (ratio) "
             "| one pass over the frames s | identical |", "|" + "---|" * 9]
    for r in rows:
        noise = f" (blur {r['noise'][0]} px, noise {r['noise'][1]})" if r["noise"] else ""
        lines.append(f"| {r['case']}{noise} | {r['width']}x{r['height']} | {r['pattern_frames']} + 2 "
                     f"| {r['before_s']:.3f} | {r['after_s']:.3f} | {r['ratio']:.1f}x "
                     f"| {r['before_cpu_s']:.3f} / {r['after_cpu_s']:.3f} ({r['cpu_ratio']:.1f}x) "
                     f"| {r['one_pass_s']:.3f} | {'yes' if r['identical'] else 'NO'} |")
    lines += ["", "| frame folder | roi | files | reading the frames s | decode_folder before s | after s "
                  "| identical |", "|" + "---|" * 7]
    for r in frows:
        lines.append(f"| {r['folder']} | {r['roi']} | {r['files']} | {r['read_s']:.3f} | {r['before_s']:.3f} "
                     f"| {r['after_s']:.3f} | {'yes' if r['identical'] else 'NO'} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--folder", action="append", default=[], help="a real render folder to time as well")
    ap.add_argument("--note", default="", help="how loaded the machine was, recorded in the JSON")
    ap.add_argument("--out", default="bench/results/decode_speed.json")
    args = ap.parse_args()
    load_at_start = os.getloadavg()
    before = before_decoder()
    rows, kept = memory_rows(before, args.repeats)
    frows = []
    with tempfile.TemporaryDirectory(prefix="bench_decode_") as tmp:
        for i, (man, frames, mask) in kept.items():
            name, w, h, *_ = CASES[i]
            folder = Path(tmp) / str(i)
            folder.mkdir()
            write_blender_folder(folder, man, frames, mask)
            frows.append(folder_row(before, f"{name} {w}x{h} (synthetic, Blender EXR layout)", folder, args.repeats))
            print(f"  folder {name}: read {frows[-1]['read_s']:.3f} s", flush=True)
    frows += [folder_row(before, f, Path(f), args.repeats) for f in args.folder]
    table = tables(rows, frows)
    print(table)
    cpuinfo = Path("/proc/cpuinfo")
    model = [ln.split(":", 1)[1].strip() for ln in (cpuinfo.read_text().splitlines() if cpuinfo.exists() else [])
             if ln.startswith("model name")]
    machine = {"cpu_count": os.cpu_count(), "cpu": model[0] if model else platform.processor(),
               "platform": platform.platform(), "python": platform.python_version(), "numpy": np.__version__,
               "load_average_at_start": load_at_start, "load_average_at_end": os.getloadavg(),
               "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"), "note": args.note}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"before": BEFORE, "repeats": args.repeats, "machine": machine, "rows": rows,
                               "folders": frows, "table": table}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
