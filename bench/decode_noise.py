"""Gray-code decoding under camera noise: coverage and valid-but-wrong pixels against the known truth.

Frames are synthesised with the project's own patterns (`matting_render.graycode`: manifest, frame_plan,
pattern_1d; the code space `matting-render patterns` writes for a monitor, 160x120 texels, one pattern per frame)
seen through a known smooth warp plus a shift, with a dark disc (an opaque or totally reflecting part: no screen)
and, at texel 1 px, a strip past the monitor's edge. `--texel 2` puts a 2x magnifying lens in front of the screen
(texels 2 px wide in the image, the upper end of what docs/FORMATS.md recommends for photos). Image formation: 3x3
samples per pixel, Gaussian blur (sigma in image px), pixel-area average, Gaussian noise (sigma in full scale,
white = 1) for each of `captures` captures, clipped and quantised to 8 bits.

    .venv/bin/python bench/decode_noise.py [--out bench/results/decode_noise.json]

coverage: valid fraction of the pixels that see the screen; valid-but-wrong: valid and landing more than 1 px from
the truth, as a fraction of all pixels (mean over the draws; worst draw beside it); median error: of valid pixels
that see the screen; off-screen valid: valid fraction of the pixels 3 px or more from any that sees the screen.
Second table, every precision (flow_coarse.exr, uncertainty.exr; docs/FORMATS.md, "Precision"): decoded at
<= 4 px: fraction of the pixels that see the screen decoded with a stated precision of 4 px or better on both
axes; wrong beyond precision: decoded pixels whose landing point misses the truth by more than the stated
precision on either axis, as a fraction of all pixels. Valid pixels decode bit for bit as before this change, so
the valid column is the before number of the same run.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from matting_render.matte.decode import decode  # noqa: E402
from matting_render.matte.graycode import CodeSpace, frame_plan, manifest, pattern_1d  # noqa: E402

W, H = 160, 120
SS = 3   # samples per pixel and axis (odd: the centre sample sits on the pixel centre)


def warp(u: np.ndarray, v: np.ndarray, texel: float = 1.0, shift=(2.6, -1.8), amp=(2.5, 2.0)) -> np.ndarray:
    """A smooth refraction-like flow (px) plus a shift; up to about 5 px, so a strip lands past the monitor.
    texel > 1: a lens magnifying the screen about the image centre, each texel `texel` px wide in the image."""
    du = amp[0] * np.sin(v / 17.0) + 0.02 * (u - 80)
    dv = amp[1] * np.cos(u / 13.0) - 0.015 * (v - 60)
    return np.stack([(u - 80) * (1 / texel - 1) + shift[0] + du / texel,
                     (v - 60) * (1 / texel - 1) + shift[1] + dv / texel], -1)


def dark(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pixels that see no screen however the frames look: a disc (an opaque or totally reflecting part)."""
    return (u - 110.0) ** 2 + (v - 64.0) ** 2 < 16.0 ** 2


def lit_codes(cs: CodeSpace, u: np.ndarray, v: np.ndarray, flow_fn=warp):
    """Texel under each sample point, and whether the point sees the screen at all."""
    f = flow_fn(u, v)
    cx = np.rint((u + f[..., 0] + cs.margin) * cs.subpixel).astype(np.int64)
    cy = np.rint((v + f[..., 1] + cs.margin) * cs.subpixel).astype(np.int64)
    lit = (cx >= 0) & (cx < cs.cols) & (cy >= 0) & (cy < cs.rows) & ~dark(u, v)
    return np.clip(cx, 0, cs.cols - 1), np.clip(cy, 0, cs.rows - 1), lit


def clean_frames(cs: CodeSpace, packed: bool, blur: float, flow_fn=warp) -> tuple[dict, dict]:
    """Noise-free frames (h, w, 3) by pattern-set name (white / black / each frame), blurred and pixel-averaged.
    Rendered past the border by 4 sigma and cropped, so the blur sees real neighbours, not padding."""
    import cv2

    pad = int(np.ceil(4 * blur)) + 1
    g = (np.arange(-pad * SS, (W + pad) * SS) - (SS - 1) / 2) / SS
    gv = (np.arange(-pad * SS, (H + pad) * SS) - (SS - 1) / 2) / SS
    u, v = np.meshgrid(g, gv)
    cx, cy, lit = lit_codes(cs, u, v, flow_fn)

    def form(plane):
        img = cv2.GaussianBlur(plane.astype(np.float32), (0, 0), blur * SS) if blur > 0 else plane
        img = img.reshape(img.shape[0] // SS, SS, img.shape[1] // SS, SS).mean((1, 3))
        return img[pad:pad + H, pad:pad + W].astype(np.float32)

    man = manifest(cs, packed, "png")
    out = {"white": np.repeat(form(lit.astype(np.float32))[..., None], 3, -1),
           "black": np.zeros((H, W, 3), np.float32)}
    for fr, pats in zip(man["frames"], frame_plan(cs, packed)):
        chans = [form((pattern_1d(cs, p)[cx] if p[0] == "x" else pattern_1d(cs, p)[cy]) * lit) for p in pats]
        if packed:   # three patterns in R, G, B (the last frame may hold fewer)
            out[fr["file"]] = np.stack(chans + [np.zeros_like(chans[0])] * (3 - len(chans)), -1)
        else:
            out[fr["file"]] = np.repeat(chans[0][..., None], 3, -1)
    return man, out


def noisy_set(man: dict, clean: dict, noise: float, captures: int, rng) -> tuple[dict, dict]:
    """A manifest and frames with `captures` noisy 8-bit captures of every frame (file lists when > 1)."""
    def shot(img):
        return np.rint(np.clip(img + rng.normal(0, noise, img.shape), 0, 1) * 255).astype(np.float32) / 255

    man = json.loads(json.dumps(man))
    frames = {}

    def names(base):
        stem, ext = base.rsplit(".", 1)
        if captures == 1:
            return base
        return [f"{stem}_c{i}.{ext}" for i in range(captures)]

    def fill(base, img):
        n = names(base)
        for name in ([n] if isinstance(n, str) else n):
            frames[name] = shot(img)
        return n

    for fr in man["frames"]:
        fr["file"] = fill(fr["file"], clean[fr["file"]])
    man["white"] = fill(man["white"], clean["white"])
    man["black"] = fill(man["black"], clean["black"])
    if captures > 1:
        man["captures"] = captures
    return man, frames


def truth(cs: CodeSpace, flow_fn=warp):
    """Landing point per pixel centre, and which pixels see the screen / are far (3 px+) from any that does."""
    import cv2

    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    q = np.stack([u, v], -1) + flow_fn(u, v)
    _, _, lit = lit_codes(cs, u, v, flow_fn)
    far = cv2.distanceTransform((~lit).astype(np.uint8), cv2.DIST_L2, 5) >= 3
    return q, lit, far


def measure(cs, scene, blur, noise, captures, seeds, packed=False) -> dict:
    """One row: `seeds` noise draws of one scene (a flow function) at one blur, pooled."""
    man, clean = clean_frames(cs, packed, blur, scene)
    q, lit, far = truth(cs, scene)
    v, u = np.mgrid[0:H, 0:W]
    draws = []
    for seed in range(seeds):
        nman, frames = noisy_set(man, clean, noise, captures, np.random.default_rng(seed))
        t0 = time.perf_counter()
        m = decode(nman, frames, mask=np.ones((H, W), bool))
        dt = time.perf_counter() - t0
        err = np.hypot(m.flow[..., 0] + u - q[..., 0], m.flow[..., 1] + v - q[..., 1])
        wrong = m.valid & (err > 1.0)
        # every decoded pixel (valid or coarse) against the precision it states, per axis
        beyond = m.decoded & ((np.abs(m.coarse_flow[..., 0] + u - q[..., 0]) > m.precision[..., 0])
                              | (np.abs(m.coarse_flow[..., 1] + v - q[..., 1]) > m.precision[..., 1]))
        prec = m.precision.max(-1)
        draws.append({"coverage": (m.valid & lit).sum() / lit.sum(), "wrong": wrong.mean(),
                      "wrong_of_valid": wrong.sum() / max(m.valid.sum(), 1), "err": err[m.valid & lit],
                      "offscreen_valid": m.valid[far].mean(), "decode_s": dt,
                      "coverage_4px": (m.decoded & lit & (prec <= 4.0)).sum() / lit.sum(),
                      "coverage_decoded": (m.decoded & lit).sum() / lit.sum(),
                      "beyond_precision": beyond.mean(), "offscreen_decoded": m.decoded[far].mean(),
                      "prec": prec[m.decoded & lit]})
    errs = np.concatenate([d["err"] for d in draws])
    precs = np.concatenate([d["prec"] for d in draws])
    row = {k: float(np.mean([d[k] for d in draws])) for k in draws[0] if k not in ("err", "prec")}
    return dict(row, blur=blur, noise=noise, captures=captures, packed=packed,
                wrong_max=float(max(d["wrong"] for d in draws)),
                beyond_precision_max=float(max(d["beyond_precision"] for d in draws)),
                median_err=float(np.median(errs)) if len(errs) else None,
                median_precision=float(np.median(precs)) if len(precs) else None)


def table(rows: list[dict]) -> str:
    lines = ["| texel px | blur px | noise | captures | coverage | valid-but-wrong (of all px) | worst draw "
             "| wrong of valid | median error px | off-screen valid |", "|" + "---|" * 10]
    for r in rows:
        med = "-" if r["median_err"] is None else f"{r['median_err']:.3f}"
        lines.append(f"| {r['texel']:g} | {r['blur']:g} | {r['noise']:g} | {r['captures']} "
                     f"| {100 * r['coverage']:.1f} % | {100 * r['wrong']:.3f} % | {100 * r['wrong_max']:.3f} % "
                     f"| {100 * r['wrong_of_valid']:.2f} % | {med} | {100 * r['offscreen_valid']:.2f} % |")
    return "\n".join(lines)


def coarse_table(rows: list[dict]) -> str:
    """Every precision (flow_coarse.exr + uncertainty.exr) beside the full-precision coverage (valid, as before)."""
    lines = ["| texel px | blur px | noise | captures | valid (full precision, as before) | decoded at <= 4 px "
             "| decoded at any precision | median stated precision px | wrong beyond precision (of all px) "
             "| worst draw | off-screen decoded |", "|" + "---|" * 11]
    for r in rows:
        med = "-" if r["median_precision"] is None else f"{r['median_precision']:g}"
        lines.append(f"| {r['texel']:g} | {r['blur']:g} | {r['noise']:g} | {r['captures']} "
                     f"| {100 * r['coverage']:.1f} % | {100 * r['coverage_4px']:.1f} % "
                     f"| {100 * r['coverage_decoded']:.1f} % | {med} | {100 * r['beyond_precision']:.3f} % "
                     f"| {100 * r['beyond_precision_max']:.3f} % | {100 * r['offscreen_decoded']:.2f} % |")
    return "\n".join(lines)


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench/results/decode_noise.json")
    ap.add_argument("--noise", default="0.02,0.05,0.1,0.15")
    ap.add_argument("--blur", default="0.75,1.5", help="Gaussian blur sigma, image px")
    ap.add_argument("--texel", default="1,2", help="texel width in the image, px (2: the screen seen through a "
                                                   "2x magnifying lens)")
    ap.add_argument("--captures", default="1,3", help="captures per frame (more than 1: at the two largest noises)")
    ap.add_argument("--seeds", type=int, default=3, help="noise draws per row (pooled)")
    args = ap.parse_args()
    cs = CodeSpace(W, H)
    noises, caps = floats(args.noise), [int(x) for x in args.captures.split(",")]
    rows = []
    for texel in floats(args.texel):
        scene = functools.partial(warp, texel=texel)
        for blur in floats(args.blur):
            for noise in noises:
                for n in caps:
                    if n > 1 and noise < sorted(noises)[-2]:
                        continue
                    rows.append(dict(measure(cs, scene, blur, noise, n, args.seeds), texel=texel))
                    print(f"  texel {texel:g} blur {blur:g} noise {noise:g} captures {n}: coverage "
                          f"{100 * rows[-1]['coverage']:.1f} % wrong {100 * rows[-1]['wrong']:.3f} %; at <= 4 px "
                          f"{100 * rows[-1]['coverage_4px']:.1f} %, beyond precision "
                          f"{100 * rows[-1]['beyond_precision']:.3f} %", flush=True)
    text, coarse = table(rows), coarse_table(rows)
    print(text + "\n\n" + coarse)
    machine = {"cpu_count": os.cpu_count(), "platform": platform.platform()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"width": W, "height": H, "code": cs.to_dict(), "seeds": args.seeds,
                               "command": " ".join(["bench/decode_noise.py"] + sys.argv[1:]),
                               "machine": machine, "rows": rows, "table": text,
                               "coarse_table": coarse}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
