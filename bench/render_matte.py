"""Matte rendering: this project's recipe, the same recipe before issue 13, and the published one, side by side in
one run, at 640x480, with the seconds per frame kind.

This recipe: packed Gray codes with inverses (subpixel 4, margin 64), refraction-only BSDF at 1 sample for the
codes, every code/white/black frame in one render (a stack of see-through screen layers, one light group each),
region of interest only; rho split into the principal path's exact Fresnel transmittance plus the reflected paths
sampled (16 samples, Cycles adaptive sampling). Before issue 13: one render per frame, rho from the Glass BSDF
alone at 64 samples. Published recipe (ReFlow6D / TOM-Net): plain binary codes, no inverses, each frame divided by
its own maximum and thresholded at 190/255, Glass BSDF roughness 0.05 at 50 samples, 10 bounces, full frame.
Flow error is measured against the exact refraction through a sphere; rho error against the exact sum over every
Fresnel branch of the sphere, and for the bottle against a 1024-sample Glass BSDF render.

    .venv/bin/python bench/render_matte.py [--out bench/results/render_matte.json] [--no-published]
        [--device auto|cpu|cuda|optix]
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

import cv2
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from matting_render.crosscheck.analytic import sphere_refraction, sphere_rho  # noqa: E402
from matting_render.dataset.models import centre, procedural  # noqa: E402
from matting_render.io import read_json  # noqa: E402
from matting_render.matte.baseline import decode_fixed_threshold  # noqa: E402
from matting_render.matte.decode import decode_folder  # noqa: E402
from matting_render.matte.frames import read_frame  # noqa: E402
from matting_render.matte.graycode import CodeSpace  # noqa: E402
from matting_render.matte.recipe import MatteRecipe  # noqa: E402
from matting_render.render.devices import DEVICE_CHOICES, choose_device_or_exit  # noqa: E402
from matting_render.render.jobs import MatteView, render_calibration  # noqa: E402

W, H = 640, 480
K = [[568.0, 0, 320.0], [0, 568.0, 240.0], [0, 0, 1]]
SPHERE_R, POSE_T, SCREEN = 50.0, [12.0, -8.0, 420.0], 750.0
TILT = trimesh.transformations.rotation_matrix(np.radians(70), [1, 0, 0])[:3, :3]  # bottle seen from the side


def recipes(mesh, R, out):
    """{recipe name: MatteView}: this project's, the same before issue 13, the published one."""
    ours = MatteView(mesh_path=str(mesh), R=R, t=POSE_T, K=K, width=W, height=H, out_dir=str(out / "ours"),
                     screen_depth=SCREEN, recipe=MatteRecipe(rho_samples=16))
    before = dataclasses.replace(ours, out_dir=str(out / "before"), recipe=MatteRecipe(
        rho_samples=64, rho_noise_threshold=0.0, stack_frames=False, rho_estimator="glass"))
    published = MatteView(mesh_path=str(mesh), R=R, t=POSE_T, K=K, width=W, height=H,
                          out_dir=str(out / "published"), screen_depth=SCREEN,
                          packed=False, inverse=False, code_kind="binary", code_bsdf="glass", code_samples=50,
                          roughness=0.05, max_bounces=10, full_frame=True,
                          recipe=MatteRecipe(rho_samples=50, rho_noise_threshold=0.0, stack_frames=False,
                                             rho_estimator="glass", code_subpixel=1, code_margin=0))
    # the sample count at which the bottle's rho (a hollow shell: more reflected light) matches the error before
    ours32 = dataclasses.replace(ours, out_dir=str(out / "ours32"), recipe=MatteRecipe(rho_samples=32))
    return {"this project": ours, "this project, rho 32": ours32, "before issue 13": before, "published": published}


def decode_published(folder: Path):
    man = read_json(folder / "manifest.json")
    x0, y0, x1, y1 = man["roi"]
    names = [f["file"] for f in man["frames"]]
    frames = {n: read_frame(folder / n, (y1 - y0, x1 - x0)) for n in names}
    mask = read_frame(folder / "mask.exr", (y1 - y0, x1 - x0))[..., 0] > 0.5
    return decode_fixed_threshold(man, frames, mask)


def flow_errors(matte, truth_flow, truth_valid, truth_mask):
    both = matte.mask & truth_mask & truth_valid & matte.valid
    e = np.linalg.norm(matte.flow - truth_flow, axis=-1)[both]
    iou = (matte.mask & truth_mask).sum() / max((matte.mask | truth_mask).sum(), 1)
    return {"epe_median": float(np.median(e)), "epe_mean": float(e.mean()), "epe_p95": float(np.percentile(e, 95)),
            "valid_fraction": float(both.sum() / max(truth_mask.sum(), 1)), "mask_iou": float(iou)}


def rho_errors(matte, truth_rho, truth_mask):
    """rho against the truth over the mask eroded by one pixel (the silhouette's polygonal rim excluded)."""
    inner = cv2.erode(truth_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & matte.mask
    e = (matte.rho - truth_rho)[inner]
    return {"rho_bias": float(e.mean()), "rho_mae": float(np.abs(e).mean()),
            "rho_p99_abs": float(np.percentile(np.abs(e), 99))}


def measure(name, recipe, view, threads, truth=None, truth_rho=None, device="cpu"):
    """One recipe on one mesh: steady-state seconds (3 views in one process, the mean of views 2-3: the first
    pays the mesh import and BVH build, as in a dataset render) per frame kind, decode, errors."""
    n = 1 if recipe == "published" else 3
    t0 = time.perf_counter()
    infos = render_calibration([view] * n, threads=threads, device=device)
    wall = time.perf_counter() - t0
    steady = infos[1:] or infos
    kinds = {k: float(np.mean([i["stage_s"].get(k, 0.0) for i in steady]))
             for k in sorted({k for i in steady for k in i["stage_s"]})}
    t1 = time.perf_counter()
    matte = decode_published(Path(view.out_dir)) if recipe == "published" else decode_folder(view.out_dir)
    dec = time.perf_counter() - t1
    render_s = float(np.mean([i["seconds"] for i in steady]))
    row = {"mesh": name, "recipe": recipe, "renders": infos[-1]["renders"], "render_s": render_s,
           "decode_s": dec, "view_s": render_s + dec, "first_view_s": infos[0]["seconds"], "process_s": wall,
           "roi": infos[-1]["roi"], "seconds_per_frame_kind": kinds, "rho_samples": view.recipe.rho_samples}
    if truth is not None:
        row.update(flow_errors(matte, *truth))
    if recipe != "published":    # the published rho is white / its own max: another quantity
        row.update(rho_errors(matte, *truth_rho))
    print(f"  {name:6s} {recipe:16s} {row['renders']:3d} renders {row['view_s']:7.2f} s", flush=True)
    return row


def table(rows) -> str:
    hdr = ("| mesh | recipe | renders | render s | decode s | s / view | x published | x before | EPE median px "
           "| EPE p95 px | mask IoU | rho samples | rho bias | rho MAE |")
    lines = [hdr, "|" + "---|" * 14]
    for r in rows:
        err = (f"{r['epe_median']:.3f} | {r['epe_p95']:.3f} | {r['mask_iou']:.4f}" if "epe_median" in r
               else "- | - | -")
        rho = f"{r['rho_bias']:+.4f} | {r['rho_mae']:.4f}" if "rho_mae" in r else "- | -"
        pub = f"{r['speedup_vs_published']:.1f}" if "speedup_vs_published" in r else "-"
        lines.append(f"| {r['mesh']} | {r['recipe']} | {r['renders']} | {r['render_s']:.2f} | {r['decode_s']:.3f} "
                     f"| {r['view_s']:.2f} | {pub} | {r['speedup_vs_before']:.2f} | {err} | {r['rho_samples']} "
                     f"| {rho} |")
    kinds = sorted({k for r in rows for k in r["seconds_per_frame_kind"]})
    lines += ["", "seconds per view and frame kind (steady state)", "",
              "| mesh | recipe | " + " | ".join(kinds) + " |", "|" + "---|" * (len(kinds) + 2)]
    for r in rows:
        lines.append(f"| {r['mesh']} | {r['recipe']} | "
                     + " | ".join(f"{r['seconds_per_frame_kind'].get(k, 0.0):.3f}" for k in kinds) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench/results/render_matte.json")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--no-published", action="store_true", help="skip the published recipe (3 minutes)")
    ap.add_argument("--device", choices=DEVICE_CHOICES, default="auto", help="Cycles device (docs/RENDERING.md)")
    args = ap.parse_args()
    device = choose_device_or_exit(args.device)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_matte_") as tmp:
        tmp = Path(tmp)
        sphere = tmp / "sphere.ply"
        trimesh.creation.uv_sphere(radius=SPHERE_R, count=[128, 256]).export(sphere)
        bottle = tmp / "bottle.ply"
        centre(procedural("bottle_0")[0]).export(bottle)
        truth = sphere_refraction(K, W, H, POSE_T, SPHERE_R, 1.5, SCREEN)
        cs = CodeSpace(W, H, 4, 64)
        sphere_rho_truth = (sphere_rho(K, W, H, POSE_T, SPHERE_R, 1.5, SCREEN, (cs.extent("x"), cs.extent("y"))),
                            truth[2])
        for name, mesh, R in (("sphere", sphere, np.eye(3)), ("bottle", bottle, TILT)):
            views = recipes(mesh, R.tolist(), tmp / name)
            if args.no_published:
                del views["published"]
            if name == "sphere":
                truth_rho = sphere_rho_truth
            else:   # no exact rho for the bottle: the Glass BSDF at 1024 samples
                ref = dataclasses.replace(views["before issue 13"], out_dir=str(tmp / name / "ref"),
                                          recipe=dataclasses.replace(views["before issue 13"].recipe,
                                                                     rho_samples=1024))
                render_calibration([ref], threads=args.threads, device=device)
                ref_matte = decode_folder(ref.out_dir)
                truth_rho = (ref_matte.rho, ref_matte.mask)
            mine = {recipe: measure(name, recipe, view, args.threads, truth if name == "sphere" else None,
                                    truth_rho, device) for recipe, view in views.items()}
            for r in mine.values():
                if "published" in mine:
                    r["speedup_vs_published"] = mine["published"]["view_s"] / r["view_s"]
                r["speedup_vs_before"] = mine["before issue 13"]["view_s"] / r["view_s"]
            rows += mine.values()
    table_md = table(rows)
    print(table_md)
    machine = {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"width": W, "height": H, "device": device, "machine": machine, "rows": rows,
                               "table": table_md}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
