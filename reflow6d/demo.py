"""`make demo`: the whole pipeline on the built-in demo dataset, ending in a report with pictures.

Each step runs the real command a user would run (subprocess), so the demo shows exactly what the CLIs do:
Gray-code mattes of a sphere and a bottle -> `matting-render render` (demo dataset) -> `viz` -> `crosscheck`
(Mitsuba) -> `validate` -> `reflow6d train` (bounded time) -> `reflow6d evaluate` -> demo_report/index.md.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from matting_render.errors import InputError

REPO = Path(__file__).resolve().parent.parent


def run(step: str, args: list[str], log: Path, allow_fail: bool = False) -> float:
    """Run one CLI step, streaming its output to the terminal and to a log; return seconds."""
    print(f"\n== {step}: {' '.join(args)}", flush=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"\n== {step}: {' '.join(args)}\n")
        proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in proc.stdout:
            f.write(line)
            if not line.lstrip().startswith(("Fra:", "00:")):  # Blender's own per-frame chatter stays in the log
                sys.stdout.write(line)
        rc = proc.wait()
    if rc != 0 and not allow_fail:
        raise InputError(log, f"demo step '{step}' failed (exit {rc}); the log says why")
    return time.perf_counter() - t0


def matte_showcase(out: Path) -> list[dict]:
    """Render and decode the Gray-code matte of a glass sphere and a bottle; PNG previews + sphere error."""
    import trimesh

    from matting_render.backgrounds import procedural_background_srgb, srgb_to_linear
    from matting_render.crosscheck.analytic import sphere_refraction
    from matting_render.dataset.models import centre, procedural
    from matting_render.io import write_png
    from matting_render.matte.decode import decode_folder
    from matting_render.matte.files import write_matte
    from matting_render.matte.flowviz import wheel_legend
    from matting_render.matte.recipe import MatteRecipe
    from matting_render.render.jobs import MatteView, render_calibration
    from matting_render.tools.composite import composite

    W, H = 320, 240
    K = [[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]
    out.mkdir(parents=True, exist_ok=True)
    sphere, bottle = out / "sphere.ply", out / "bottle.ply"
    trimesh.creation.uv_sphere(radius=45, count=[128, 256]).export(sphere)
    centre(procedural("bottle_0")[0]).export(bottle)
    tilt = trimesh.transformations.rotation_matrix(np.radians(80), [1, 0, 0])[:3, :3]
    views = [MatteView(str(sphere), np.eye(3).tolist(), [0, 0, 400.0], K, W, H, str(out / "frames_sphere"),
                       screen_depth=700.0, recipe=MatteRecipe(rho_samples=32)),
             MatteView(str(bottle), tilt.tolist(), [0, 0, 450.0], K, W, H, str(out / "frames_bottle"),
                       screen_depth=700.0, recipe=MatteRecipe(rho_samples=32))]
    info = render_calibration(views, work_dir=out / "jobs")   # job files beside the frames, not in /tmp
    shutil.rmtree(out / "jobs")
    write_png(out / "wheel.png", wheel_legend(96))
    background = srgb_to_linear(procedural_background_srgb(W, H, np.random.default_rng(3)))
    rows = []
    for name, view, inf in zip(("sphere", "bottle"), views, info):
        matte = decode_folder(view.out_dir)
        write_matte(out / name, matte)
        comp = composite(background, matte.flow, matte.rho, matte.mask)
        write_png(out / name / "composite.png", (np.clip(comp, 0, 1) * 255 + 0.5).astype(np.uint8))
        row = {"name": name, "renders": inf["renders"], "seconds": inf["seconds"],
               "mask_px": int(matte.mask.sum()), "valid_px": int((matte.valid & matte.mask).sum())}
        if name == "sphere":
            flow, valid, mask = sphere_refraction(K, W, H, [0, 0, 400.0], 45, 1.5, 700.0)
            both = valid & mask & matte.valid & matte.mask
            e = np.linalg.norm(matte.flow - flow, axis=-1)[both]
            row.update(epe_median=float(np.median(e)), epe_p95=float(np.percentile(e, 95)))
        rows.append(row)
        shutil.rmtree(view.out_dir)
    write_png(out / "background.png", (background * 255 + 0.5).astype(np.uint8))
    return rows


def md_table(rows: list[list], header: list[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_report(report: Path, ctx: dict) -> Path:
    rel = lambda p: Path(p).resolve().relative_to(report.resolve()).as_posix()  # noqa: E731
    s = ["# ReFlow6D toolkit demo report", "",
         f"Made by `make demo` on {time.strftime('%Y-%m-%d %H:%M')}; steps and seconds: "
         + ", ".join(f"{k} {v:.0f} s" for k, v in ctx["timings"].items()) + ".", ""]
    s += ["## 1. Gray-code mattes (headless Blender, decoded)", "",
          "Flow (Middlebury colour wheel, key on the right), attenuation rho, mask, and the matte composited "
          "over a new background with TOM-Net's equation.", ""]
    for r in ctx["showcase"]:
        d = f"matte/{r['name']}"
        s.append(f"**{r['name']}**: {r['renders']} renders, {r['seconds']:.1f} s"
                 + (f", flow error against the exact sphere refraction: median {r['epe_median']:.3f} px, "
                    f"p95 {r['epe_p95']:.3f} px" if "epe_median" in r else "") + "  ")
        s.append(" ".join(f"![{k}]({d}/{k}.png)" for k in ("flow", "rho", "mask", "composite"))
                 + " ![wheel](matte/wheel.png)")
        s.append("")
    s += ["## 2. The demo dataset (BOP layout, with mattes)", "",
          f"`{ctx['data']}`: {ctx['n_images']} images. One row per instance: RGB crop, flow, rho, mask, "
          "visible mask, xyz.", "", f"![contact sheet]({rel(ctx['sheet'])})", ""]
    s += ["## 3. Mitsuba 3 cross-check of the rendered refraction", ""]
    if ctx.get("crosscheck"):
        s += [ctx["crosscheck"], ""]
    s += ["## 4. Matte validation (Blender render in front of a photo vs the matte composite)", ""]
    for name, img, rep in ctx.get("validate", []):
        s += [f"**{name}** (![background]({rel(img)}))", "", validate_table(rep), ""]
    s += ["On the white screen only mask and rho matter. On a textured image, light that reached the camera after "
          "internal reflections comes from other screen points than the principal refracted ray: one flow vector "
          "per pixel (TOM-Net's model) cannot place it, which bounds the PSNR (target >= 30 dB; TOM-Net reported "
          "21.8 dB for learned mattes on photos).", ""]
    s += ["## 5. Training", "", ctx.get("train_note", ""), "", f"![curves]({rel(ctx['curves'])})", ""]
    s += ["## 6. Evaluation (BOP metrics on the held-out test split)", ""]
    if ctx.get("metrics_md"):
        s += [ctx["metrics_md"], ""]
    for p in ctx.get("overlays", [])[:6]:
        s.append(f"![overlay]({rel(p)})")
    s += ["", "GT 3D box green, estimate blue."]
    path = report / "index.md"
    path.write_text("\n".join(s) + "\n")
    return path


def run_demo(out, report, iterations: int = 1500, views: int | None = None) -> Path:
    """The whole pipeline on the demo dataset (working folder `out`), a report with pictures in `report`; returns
    the report's index.md."""
    out, report = Path(out), Path(report)
    out.mkdir(parents=True, exist_ok=True)
    if report.exists():
        shutil.rmtree(report)
    report.mkdir(parents=True)
    demo = Demo(out, report, out / "demo.log")
    print("== Gray-code mattes of a sphere and a bottle", flush=True)
    t0 = time.perf_counter()
    demo.ctx["showcase"] = matte_showcase(report / "matte")
    demo.ctx["timings"]["mattes"] = time.perf_counter() - t0
    demo.render_dataset(views)
    demo.check_mattes()
    demo.learn(iterations)
    path = write_report(report, demo.ctx)
    print(f"\nreport: {path.resolve()}  (log: {demo.log.resolve()})", flush=True)
    return path


class Demo:
    """The demo's steps, each a real command (subprocess), filling `ctx` for the report."""

    def __init__(self, out: Path, report: Path, log: Path):
        self.out, self.report, self.log = out, report, log
        self.mr, self.r6 = [sys.executable, "-m", "matting_render.cli"], [sys.executable, "-m", "reflow6d.cli"]
        self.data, self.run_dir = out / "data", out / "run"
        self.ctx: dict = {"timings": {}, "data": str(self.data)}

    def step(self, name: str, args: list[str], allow_fail: bool = False, timing: str | None = None) -> None:
        seconds = run(name, args, self.log, allow_fail)
        if timing:
            self.ctx["timings"][timing] = seconds

    def render_dataset(self, views) -> None:
        from matting_render import bop

        self.step("render", self.mr + ["render", "--config", "configs/datasets/demo.yaml", "--out", str(self.data),
                                       "--resume"] + (["--views", str(views)] if views else []), timing="render")
        self.ctx["n_images"] = len({(i.split, i.im_id) for i in bop.instances(self.data)})
        self.ctx["sheet"] = self.report / "contact_sheet.png"
        self.step("viz", self.mr + ["viz", str(self.data), "--out", str(self.ctx["sheet"])], timing="viz")

    def check_mattes(self) -> None:
        """Mitsuba cross-check, then validation on a white screen (mask and rho only) and on a textured image
        (the single-flow model's limit)."""
        xc = self.report / "crosscheck.json"
        # the stock judgement (per instance, rho against its sample noise); --views only bounds the time
        self.step("crosscheck", self.mr + ["crosscheck", str(self.data), "--report", str(xc), "--views", "3"],
                  allow_fail=True, timing="crosscheck")
        if xc.exists():
            self.ctx["crosscheck"] = crosscheck_table(json.loads(xc.read_text()))
        bg, white = self.report / "matte" / "background_full.png", self.report / "matte" / "white_full.png"
        make_background(self.data, bg, white)
        self.ctx["validate"] = []
        t0 = time.perf_counter()
        for name, img in (("white screen", white), ("textured image", bg)):
            val = self.report / f"validate_{'white' if img == white else 'textured'}.json"
            self.step(f"validate ({name})", self.mr + ["validate", str(self.data), "--background", str(img),
                                                       "--report", str(val), "--max-instances", "8"], allow_fail=True)
            if val.exists():
                self.ctx["validate"].append((name, img, json.loads(val.read_text())))
        self.ctx["timings"]["validate"] = time.perf_counter() - t0

    def learn(self, iterations: int) -> None:
        ctx, run_dir = self.ctx, self.run_dir
        self.step("train", self.r6 + ["train", "--data", str(self.data), "--config", "configs/train/reflow6d_cpu.yaml",
                                      "--out", str(run_dir), "--iterations", str(iterations)], timing="train")
        shutil.copy(run_dir / "curves.png", self.report / "curves.png")
        ctx["curves"] = self.report / "curves.png"
        ctx["train_note"] = (f"ResNet-18, input 128, head 128 channels, {iterations} iterations on the CPU "
                             f"({ctx['timings']['train'] / 60:.1f} min). Curves of every loss:")
        ev = run_dir / "eval"
        self.step("evaluate", self.r6 + ["evaluate", "--data", str(self.data), "--split", "test", "--checkpoint",
                                         str(run_dir / "last.pt"), "--out", str(ev)], timing="evaluate")
        if (ev / "metrics.md").exists():
            ctx["metrics_md"] = (ev / "metrics.md").read_text()
        shutil.copytree(ev / "overlays", self.report / "overlays", dirs_exist_ok=True)
        ctx["overlays"] = sorted((self.report / "overlays").glob("*.png"))


def crosscheck_table(rep: dict) -> str:
    def f(v, spec):
        return "-" if v is None else format(v, spec)

    def status(m):  # with --scope overall only the pooled numbers are judged
        if rep.get("scope") == "overall":
            return ""
        return "pass" if m.get("passed") else "FAIL " + "; ".join(m.get("failures", []))

    def row(name, m, verdict):
        return [name, f(m.get("epe_median"), ".3f"), f(m.get("epe_p95"), ".3f"), f(m.get("mask_iou"), ".4f"),
                f(m.get("rho_bias"), "+.4f"), f(m.get("rho_mae_inliers"), ".4f"), f(m.get("rho_mae_expected"), ".4f"),
                verdict]

    rows = [row(m["instance"], m, status(m)) for m in rep.get("instances", [])]
    rows.append(row("**overall**", rep.get("overall", {}), "pass" if rep.get("passed") else "FAIL"))
    return (md_table(rows, ["instance", "EPE median px", "EPE p95 px", "mask IoU", "rho bias", "rho MAE",
                            "rho MAE of the noise", ""])
            + f"\n\nMitsuba variant {rep.get('variant', '?')}, rho at {rep.get('rho_spp')} spp. Targets, judged on the "
            f"{'pooled numbers' if rep.get('scope') == 'overall' else 'instances and the pooled numbers'}: median "
            "<= 0.25 px, p95 <= 1 px, mask IoU >= 0.99, |rho bias| <= 0.005, rho MAE within 1.25x of what the two "
            "renders' sample counts give (docs/CROSSCHECK.md).")


def validate_table(rep: dict) -> str:
    rows = [[f"{r['split']} {r['im_id']}/{r['k']} (obj {r['obj_id']})", f"{r['psnr_box']:.1f}", f"{r['ssim_box']:.3f}"]
            for r in rep.get("instances", [])]
    return (md_table(rows, ["instance", "PSNR dB (box)", "SSIM (box)"])
            + f"\n\nMean PSNR {rep['mean_psnr_box']:.1f} dB, SSIM {rep['mean_ssim_box']:.3f} inside the object boxes.")


def make_background(data: Path, textured: Path, white: Path) -> None:
    from matting_render import bop
    from matting_render.backgrounds import procedural_background_srgb
    from matting_render.io import write_png

    cam = bop.read_camera(data)
    h, w = int(cam["height"]), int(cam["width"])
    bg = procedural_background_srgb(w, h, np.random.default_rng(11))
    write_png(textured, (bg * 255 + 0.5).astype(np.uint8))
    write_png(white, np.full((h, w, 3), 255, np.uint8))


if __name__ == "__main__":   # `python -m reflow6d.demo` = `reflow6d demo` (make demo)
    from reflow6d.cli import main

    main(["demo", *sys.argv[1:]])
