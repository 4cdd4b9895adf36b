"""Device independence of the matte: the same views rendered on the CPU and on `--device`, decoded, compared, timed.

The code frames are one ray per pixel centre at 1 sample, so the decoded flow must be the same on any device (a
texel apart at most where a ray lands within float round-off of a texel edge) and the mask too; rho is sampled, so
it must agree within sample noise: the CPU renders the views a second time with another Cycles seed, and the
device's rho may differ from the CPU's no more than that (MAE within 1.25x + 0.001, mean within 0.001 + 3 sigma).
The views: `bench/render_matte.py`'s sphere and bottle (640x480, this project's recipe, rho at 16 samples) at N
poses. Each run renders all views in one Blender process; s / view is the steady state (views 2..N), as in a
dataset render.

    .venv/bin/python bench/device_check.py --device cuda [--views 8] [--out bench/results/device_check.json]

With `--device cpu` the compared run is a CPU run too: a sanity check of the script (it must agree exactly). Exit 1
when a view fails a limit, 2 when the device is not there.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from render_matte import POSE_T, SCREEN, SPHERE_R, TILT, H, K, W  # noqa: E402

from matting_render.dataset.models import centre, procedural  # noqa: E402
from matting_render.errors import InputError  # noqa: E402
from matting_render.matte.decode import decode_folder  # noqa: E402
from matting_render.matte.recipe import MatteRecipe  # noqa: E402
from matting_render.render.devices import DEVICE_CHOICES, DEVICE_SETTINGS, choose_device  # noqa: E402
from matting_render.render.jobs import MatteView, render_calibration  # noqa: E402

FLOW_EPS = 1e-4           # px: "the same flow" (float32 round-off of flows of up to a few hundred px)
# Limits per view: the flow and the mask the same; rho no further from the CPU's than the CPU's own sample noise
LIMITS = {"min_flow_same_frac": 0.999, "max_mask_xor_frac": 0.001, "min_valid_agreement": 0.999,
          "max_rho_bias": 0.001, "rho_mae_margin": 0.25, "rho_mae_tolerance": 0.001}


def compare(ref, other, noise) -> dict:
    """Metrics of `other`'s matte against the reference's (decode.Matte each); `noise`: the reference device's
    matte at another seed, whose rho differs from `ref`'s by sample noise alone."""
    both = ref.mask & other.mask & ref.valid & other.valid
    d = np.abs(np.asarray(ref.flow, np.float64) - other.flow)[both].max(axis=-1, initial=0.0)   # per pixel
    union, inter = ref.mask | other.mask, ref.mask & other.mask
    rho_d = (np.asarray(other.rho, np.float64) - ref.rho)[inter]
    rho_e = (np.asarray(noise.rho, np.float64) - ref.rho)[inter & noise.mask]
    return {"flow_px": int(both.sum()), "flow_max_abs": float(d.max(initial=0.0)),
            "flow_median_abs": float(np.median(d)) if d.size else 0.0,
            "flow_same_frac": float((d <= FLOW_EPS).mean()) if d.size else 1.0,
            "flow_differ_px": int((d > FLOW_EPS).sum()), "mask_xor_px": int((ref.mask ^ other.mask).sum()),
            "mask_xor_frac": float((ref.mask ^ other.mask).sum() / max(union.sum(), 1)),
            "valid_agreement": float((ref.valid == other.valid)[union].mean()) if union.any() else 1.0,
            "rho_px": int(rho_d.size), "rho_bias": float(rho_d.mean()) if rho_d.size else 0.0,
            "rho_mae": float(np.abs(rho_d).mean()) if rho_d.size else 0.0,
            "rho_noise_mae": float(np.abs(rho_e).mean()) if rho_e.size else 0.0,
            # the std of a mean of independent pixel differences of the noise's size
            "rho_bias_sigma": float(rho_e.std() / np.sqrt(max(rho_d.size, 1))) if rho_e.size else 0.0}


def failures(m: dict) -> list[str]:
    """The limits a view's metrics break ([] when it passes)."""
    fails = []
    if m["flow_same_frac"] < LIMITS["min_flow_same_frac"]:
        fails.append(f"flow the same at {m['flow_same_frac']:.4f} of the pixels < {LIMITS['min_flow_same_frac']}")
    if m["mask_xor_frac"] > LIMITS["max_mask_xor_frac"]:
        fails.append(f"masks differ at {m['mask_xor_px']} px ({m['mask_xor_frac']:.4f})")
    if m["valid_agreement"] < LIMITS["min_valid_agreement"]:
        fails.append(f"valid agreement {m['valid_agreement']:.4f} < {LIMITS['min_valid_agreement']}")
    lim_b = LIMITS["max_rho_bias"] + 3.0 * m["rho_bias_sigma"]
    if abs(m["rho_bias"]) > lim_b:
        fails.append(f"rho_bias {m['rho_bias']:+.4f} beyond +-{lim_b:.4f}")
    lim_m = m["rho_noise_mae"] * (1.0 + LIMITS["rho_mae_margin"]) + LIMITS["rho_mae_tolerance"]
    if m["rho_mae"] > lim_m:
        fails.append(f"rho_mae {m['rho_mae']:.4f} > {lim_m:.4f} (CPU noise {m['rho_noise_mae']:.4f})")
    return fails


def views(n: int, tmp: Path) -> list[MatteView]:
    """n views alternating the sphere and the side-on bottle, each turned and shifted a little."""
    sphere, bottle = tmp / "sphere.ply", tmp / "bottle.ply"
    trimesh.creation.uv_sphere(radius=SPHERE_R, count=[128, 256]).export(sphere)
    centre(procedural("bottle_0")[0]).export(bottle)
    out = []
    for i in range(n):
        turn = trimesh.transformations.rotation_matrix(np.radians(25.0 * i), [0, 1, 0])[:3, :3]
        R = turn @ (TILT if i % 2 else np.eye(3))
        t = [POSE_T[0] + 6.0 * (i % 3 - 1), POSE_T[1] + 4.0 * ((i // 3) % 3 - 1), POSE_T[2]]
        out.append(MatteView(mesh_path=str(bottle if i % 2 else sphere), R=R.tolist(), t=t, K=K, width=W, height=H,
                             out_dir=str(tmp / f"view_{i}"), screen_depth=SCREEN,
                             recipe=MatteRecipe(rho_samples=16)))
    return out


def render_on(device: str, base: list[MatteView], out: Path, threads: int, seed: int = 0) -> tuple[list, dict]:
    """The views rendered on `device` (Cycles seed `seed`) in one Blender process and decoded: (mattes, timing)."""
    vs = [dataclasses.replace(v, out_dir=str(out / f"{device}_{seed}" / Path(v.out_dir).name), seed=seed)
          for v in base]
    t0 = time.perf_counter()
    infos = render_calibration(vs, threads=threads, device=device)
    wall = time.perf_counter() - t0
    steady = infos[1:] or infos
    return [decode_folder(v.out_dir) for v in vs], {
        "device": device, "seed": seed, "process_s": wall, "first_view_s": infos[0]["seconds"],
        "view_s": float(np.mean([i["seconds"] for i in steady]))}


def table(rows: list[dict], timing: list[dict]) -> str:
    lines = ["| view | mesh | flow px | same flow | max abs px | mask xor px | valid agr. | rho bias "
             "| rho MAE / CPU noise | result |", "|" + "---|" * 10]
    for r in rows:
        lines.append(f"| {r['view']} | {r['mesh']} | {r['flow_px']} | {r['flow_same_frac']:.4f} "
                     f"| {r['flow_max_abs']:.3g} | {r['mask_xor_px']} | {r['valid_agreement']:.4f} "
                     f"| {r['rho_bias']:+.4f} | {r['rho_mae']:.4f} / {r['rho_noise_mae']:.4f} "
                     f"| {'ok' if not r['failures'] else 'FAIL: ' + '; '.join(r['failures'])} |")
    lines += ["", "| run | device | seed | Blender process s | first view s | s / view (steady) |",
              "|" + "---|" * 6]
    lines += [f"| {name} | {t['device']} | {t['seed']} | {t['process_s']:.2f} | {t['first_view_s']:.2f} "
              f"| {t['view_s']:.3f} |" for name, t in zip(("reference", "CPU noise", "compared"), timing)]
    return "\n".join(lines)


def main() -> int:
    try:
        return run()
    except InputError as e:    # a GPU that is not there, a Blender error: one line, exit 2
        print(f"error: {e}", file=sys.stderr)
        return 2


def run() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=DEVICE_CHOICES, default="auto", help="the device compared with the CPU")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--threads", type=int, default=0, help="Cycles threads (0: every core)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "device_check.json"))
    args = ap.parse_args()
    device = choose_device(args.device)
    with tempfile.TemporaryDirectory(prefix="bench_device_") as tmp:
        tmp = Path(tmp)
        base = views(args.views, tmp)
        ref, t_ref = render_on("cpu", base, tmp, args.threads)
        noise, t_noise = render_on("cpu", base, tmp, args.threads, seed=1)     # the CPU's own sample noise
        other, t_dev = render_on(device, base, tmp / "compared", args.threads)
    rows = []
    for i, (a, b, c) in enumerate(zip(ref, other, noise, strict=True)):
        m = compare(a, b, c)
        rows.append(dict(m, view=i, mesh=Path(base[i].mesh_path).stem, failures=failures(m)))
    md = table(rows, [t_ref, t_noise, t_dev])
    print(md)
    passed = not any(r["failures"] for r in rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "device": device, "requested": args.device, "reference": "cpu", "width": W, "height": H,
        "settings": {d: dataclasses.asdict(DEVICE_SETTINGS[d]) for d in ("cpu", device)},
        "limits": dict(LIMITS, flow_eps_px=FLOW_EPS), "timing": [t_ref, t_noise, t_dev],
        "speedup": t_ref["view_s"] / t_dev["view_s"], "passed": passed, "views": rows, "table": md,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()}}, indent=2))
    print(f"device check {'passed' if passed else 'FAILED'}: {device} against the CPU; wrote {out}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
