"""The click commands of `matting-render` (cli.py imports this module lazily). The work is in the stage modules,
which import without click: a command only reads its arguments, calls its stage and prints where it wrote."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import click
import numpy as np

from .cli import Finite
from .config import RenderConfig, load_config
from .crosscheck.compare import DEFAULT_THRESHOLDS, RHO_OUTLIER_Z, crosscheck_dataset, report_table
from .crosscheck.mitsuba_setup import AUTO_VARIANTS
from .dataset.annotate import OUTPUTS, REPORT, Options, annotate_dataset, options_with_overrides
from .dataset.annotate_records import summarize, summary_table
from .dataset.writer import render_dataset
from .errors import InputError
from .matte.decode import DecodeOptions, decode_folder
from .matte.files import write_matte
from .matte.graycode import CodeSpace, write_pattern_set
from .matte.recipe import RHO_ESTIMATORS, MatteRecipe
from .render.devices import DEVICE_CHOICES, DEVICE_HELP
from .render.jobs import DEFAULT_WORKERS
from .tools.composite import composite, dataset_instances, load_background, validate
from .tools.viz import HEADER_PX, PANELS, contact_sheet


@click.command("patterns")
@click.option("--width", type=int, required=True, help="Screen width in pixels (the view the code must cover).")
@click.option("--height", type=int, required=True, help="Screen height in pixels.")
@click.option("--out", "out", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option("--subpixel", type=int, default=1, show_default=True,
              help="Texels per pixel along each axis (renders use 4; a real monitor 1).")
@click.option("--margin", type=int, default=0, show_default=True, help="Pixels of code beyond each border.")
@click.option("--packed/--no-packed", default=False, show_default=True,
              help="Three patterns per frame in R, G, B (clear glass does not mix channels).")
def patterns_cmd(width, height, out, subpixel, margin, packed):
    """Write Gray-code patterns (each with its inverse), white and black frames as 16-bit PNGs + manifest.json."""
    cs = CodeSpace(width, height, subpixel, margin)
    man = write_pattern_set(Path(out), cs, packed)
    click.echo(f"{len(man['frames'])} pattern frames + white + black ({cs.bits_x} + {cs.bits_y} bits, "
               f"{cs.cols}x{cs.rows} px) written to {out}")


def parse_shard(value: str, env=None) -> tuple[int, int]:
    """K/N, or auto: this SLURM array task's place in the array range (0-31, 1-32, 0-310:10) out of its count."""
    if value == "auto":
        return slurm_shard(os.environ if env is None else env)
    try:
        k, n = (int(x) for x in value.split("/"))
    except ValueError:
        raise click.BadParameter("expected K/N (e.g. 0/4) or auto (a SLURM array task)") from None
    if not (n >= 1 and 0 <= k < n):
        raise click.BadParameter("need 0 <= K < N")
    return k, n


def slurm_shard(env) -> tuple[int, int]:
    where = "--shard auto"
    if not env.get("SLURM_ARRAY_TASK_ID"):
        raise InputError(where, "not a SLURM array task (SLURM_ARRAY_TASK_ID unset): submit with sbatch --array, "
                                "or give --shard K/N")
    try:
        task, lo = int(env["SLURM_ARRAY_TASK_ID"]), int(env.get("SLURM_ARRAY_TASK_MIN", 0))
        step = int(env.get("SLURM_ARRAY_TASK_STEP") or 1)
        if env.get("SLURM_ARRAY_TASK_COUNT"):
            n = int(env["SLURM_ARRAY_TASK_COUNT"])
        else:
            n = (int(env["SLURM_ARRAY_TASK_MAX"]) - lo) // step + 1
    except (KeyError, ValueError):
        raise InputError(where, "SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_MAX or _COUNT missing or not "
                                "integers") from None
    k, rem = divmod(task - lo, step)
    if rem or not 0 <= k < n:
        raise InputError(where, f"task {task} is not in the array range {lo}-...:{step} of {n} tasks: "
                                "--array must be a range (MIN-MAX[:STEP])")
    click.echo(f"shard {k}/{n} (SLURM array task {task})")   # the job log says which share it rendered
    return k, n


@click.command("render")
@click.option("--config", "config", required=True, type=click.Path(dir_okay=False),
              help="Dataset config: a file, or a stock config's name (tod, trans32k6d, demo, ...: `matting-render "
                   "configs` lists them).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Dataset folder (BOP layout).")
@click.option("--views", type=click.IntRange(min=0), default=None, help="Images per split (overrides the config).")
@click.option("--workers", type=click.IntRange(min=1), default=DEFAULT_WORKERS, show_default=True,
              help="Blender processes run at once, each with every CPU thread: one renders while another's "
                   "views are written.")
@click.option("--shard", default="0/1", show_default=True,
              help="K/N: render every N-th image starting at K (0 <= K < N), for N jobs writing one dataset; "
                   "auto: this SLURM array task's share.")
@click.option("--resume", is_flag=True, help="Keep finished images; render only the missing ones.")
@click.option("--models-dir", type=click.Path(file_okay=False), default=None,
              help="Folder of CAD models (replaces the config's models_dir).")
@click.option("--chunk", type=click.IntRange(min=1), default=None,
              help="Images per Blender process (default: up to 16, so every worker gets work; a kill loses at "
                   "most one chunk).")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True, help=DEVICE_HELP)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config value, any depth (e.g. scene.distance_mm=[300,400], splits.test.views=20; "
                   "parsed as YAML, checked like the file's); repeatable.")
@click.option("--quiet", is_flag=True, help="No progress bars (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def render_cmd(config, out, views, workers, shard, resume, models_dir, chunk, device, overrides, quiet):
    """Render a BOP dataset of glass objects: RGB, depth, masks, xyz and the refractive matte (flow, rho)."""
    cfg = load_config(config, models_dir=models_dir, overrides=overrides)
    if views is not None:
        cfg = cfg.with_views(views)
    res = render_dataset(cfg, out, workers=workers, shard=parse_shard(shard), resume=resume,
                         chunk=chunk, device=device, progress=not quiet)
    n = res["rendered"]
    per = res["seconds"] / n if n else 0.0
    imgs = ", ".join(f"{k}: {v}" for k, v in res["images"].items())
    click.echo(f"rendered {n} images in {res['seconds']:.1f} s ({per:.2f} s/image); dataset holds {imgs}; "
               f"wrote {out}")


@click.command("annotate")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--split", required=True, help="Split folder to annotate (train, test, ...).")
@click.option("--models-dir", type=click.Path(file_okay=False), default=None,
              help="Folder of obj_XXXXXX.ply models in mm [default: DATASET/models, else DATASET/models_eval].")
@click.option("--obj", "obj_ids", multiple=True,
              help="Only instances of this object: an obj_id, obj_000003 or a name of models/objects.yaml "
                   "(repeatable).")
@click.option("--min-visib", type=Finite(0.0, 1.0), default=None,
              help="Only instances with scene_gt_info visib_fract >= this [default: all].")
@click.option("--screen-offset-mm", type=Finite(min=0.0, min_open=True), default=None,
              help=f"Screen this far behind the object's bounding sphere [default: {Options.screen_offset_mm:g}].")
@click.option("--screen-depth-mm", type=Finite(min=0.0, min_open=True), default=None,
              help="Fixed screen depth (camera z, mm) instead; must be behind every object.")
@click.option("--ior", type=Finite(min=1.0), default=None,
              help=f"Index of refraction [default: models/objects.yaml's, else {RenderConfig.ior:g}].")
@click.option("--rho-samples", type=click.IntRange(min=1), default=MatteRecipe.rho_samples, show_default=True,
              help="Cycles samples per pixel of rho.")
@click.option("--rho-noise-threshold", type=Finite(0.0, 1.0), default=MatteRecipe.rho_noise_threshold,
              show_default=True, help="Cycles adaptive sampling of rho (0: --rho-samples in every pixel).")
@click.option("--rho-estimator", type=click.Choice(RHO_ESTIMATORS), default=MatteRecipe.rho_estimator,
              show_default=True, help="split: exact principal path + sampled reflections; glass: all sampled.")
@click.option("--stack-frames/--no-stack-frames", default=MatteRecipe.stack_frames, show_default=True,
              help="Code, white and black frames in one render (else one render each).")
@click.option("--code-subpixel", type=click.IntRange(1, 16), default=MatteRecipe.code_subpixel, show_default=True,
              help="Code-space texels per pixel.")
@click.option("--code-margin", type=click.IntRange(min=0), default=MatteRecipe.code_margin, show_default=True,
              help="Pixels the Gray-code screen reaches beyond each image border.")
@click.option("--crease-deg", type=Finite(0.0, 180.0), default=Options.crease_deg, show_default=True,
              help="Shading normals: edges bent more than this are sharp (180: keep every file normal).")
@click.option("--workers", type=click.IntRange(min=1), default=DEFAULT_WORKERS, show_default=True,
              help="Blender processes run at once, each with every CPU thread: one renders while another's "
                   "views are written.")
@click.option("--shard", default="0/1", show_default=True,
              help="K/N: annotate every N-th image starting at K; auto: this SLURM array task's share.")
@click.option("--resume", is_flag=True, help="Keep finished instances; annotate only the missing ones.")
@click.option("--chunk", type=click.IntRange(min=1), default=None, help="Images per Blender process.")
@click.option("--repair", is_flag=True, help="Close small holes of open meshes (a repaired copy is rendered).")
@click.option("--min-iou", type=Finite(0.0, 1.0), default=None,
              help="Exit 1 when an instance's silhouette IoU with mask/ is below this (after writing everything).")
@click.option("--report", type=click.Path(dir_okay=False), default=None, help=f"[default: DATASET/{REPORT}]")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True, help=DEVICE_HELP)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Set a key annotate shares with a dataset config, checked as there (render.rho_samples=32, "
                   "render.ior=1.45, scene.screen_offset_mm=120, ...); applied after the options; repeatable.")
@click.option("--quiet", is_flag=True, help="No progress bars (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def annotate_cmd(dataset, split, models_dir, obj_ids, min_visib, screen_offset_mm, screen_depth_mm, ior,
                 rho_samples, rho_noise_threshold, rho_estimator, stack_frames, code_subpixel, code_margin,
                 crease_deg, workers, shard, resume, chunk, repair, min_iou, report, device, overrides, quiet):
    """Refractive mattes (flow, rho, xyz, mask_matte) for the GT poses of an existing BOP dataset."""
    if screen_offset_mm is not None and screen_depth_mm is not None:
        raise click.UsageError("give --screen-offset-mm or --screen-depth-mm, not both")
    opts = Options(screen_offset_mm=Options.screen_offset_mm if screen_offset_mm is None else screen_offset_mm,
                   screen_depth_mm=screen_depth_mm, ior=ior, crease_deg=crease_deg, models_dir=models_dir,
                   repair=repair, recipe=MatteRecipe(rho_samples, rho_noise_threshold, stack_frames, rho_estimator,
                                                     code_subpixel, code_margin))
    opts = options_with_overrides(opts, overrides)
    res = annotate_dataset(dataset, split, opts, obj_ids, min_visib, workers, parse_shard(shard), resume, chunk,
                           report, device=device, progress=not quiet)
    echo_result(dataset, split, res)
    low = [r for r in res["rows"] if min_iou is not None and r.get("iou") is not None and r["iou"] < min_iou]
    if low:
        click.echo(f"annotate: {len(low)} of {len(res['rows'])} instances have a silhouette IoU below --min-iou "
                   f"{min_iou:g} (worst: {min(low, key=lambda r: r['iou'])['instance']})", err=True)
        sys.exit(1)


def echo_result(dataset, split: str, res: dict) -> None:
    n = res["rendered"]
    per = f" ({res['seconds'] / n:.2f} s/instance)" if n else ""
    for oid, rep in res["repaired"].items():
        click.echo(f"repaired obj_id {oid}: closed {rep['open_edges']} open edges with {rep['faces_added']} faces "
                   "(rendered from a copy; the dataset's model is unchanged)")
    click.echo(summary_table(summarize(res["rows"])))
    wrote = ", ".join(f"{k}/" for k in OUTPUTS)
    click.echo(f"annotated {n} instances in {res['seconds']:.1f} s{per}; wrote {wrote} and "
               f"scene_rfa.json in {Path(dataset) / split}/*/ and the report {res['report']}")


@click.command("decode-graycode")
@click.argument("frames_dir", type=click.Path(file_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Output folder (default: FRAMES_DIR/decoded).")
@click.option("--reference", type=click.Path(file_okay=False), default=None,
              help="Photos: the same patterns captured without the object (same camera and monitor, undistorted). "
                   "Maps screen texels to image pixels, gives the mask and rho (white over the reference's white).")
@click.option("--min-contrast", type=Finite(), default=DecodeOptions.min_contrast, show_default=True,
              help="A bit is trusted when |P - inverse| >= this fraction of (white - black).")
@click.option("--min-signal", type=Finite(), default=DecodeOptions.min_signal, show_default=True,
              help="Pixels whose white - black is below this (unit scale) see no screen: invalid.")
def decode_cmd(frames_dir, out, reference, min_contrast, min_signal):
    """Decode a Gray-code frame folder (manifest.json + EXR/PNG/JPG frames) into flow.exr, rho.exr, mask.exr."""
    import time

    from . import io

    t0 = time.perf_counter()
    matte = decode_folder(frames_dir, DecodeOptions(min_contrast, min_signal), reference=reference)
    dt = time.perf_counter() - t0
    out = Path(out) if out else Path(frames_dir) / "decoded"
    with io.all_or_nothing(out):   # a write that fails halfway leaves none of the files
        write_matte(out, matte)
    m = matte.mask
    ref = ""
    if matte.screen is not None:
        ref = (f" (screen map from {reference}: rms {matte.screen.rms_px:.2f} px, "
               f"{100 * matte.screen.inlier_fraction:.0f} % inliers)")
    click.echo(f"decoded in {dt:.2f} s{ref}: mask {int(m.sum())} px, valid {int((matte.valid & m).sum())} px "
               f"inside; wrote flow.exr, rho.exr, mask.exr, flow_coarse.exr, uncertainty.exr and previews to {out}")


@click.command("crosscheck")
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("--split", default=None, help="Only this split (default: every split with scene_rfa.json).")
@click.option("--views", type=int, default=None, help="Only the first N images of each split.")
@click.option("--report", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON report path [default: DATASET/crosscheck.json]; heatmaps go beside it in "
                   "<report stem>_heatmaps/.")
@click.option("--max-median-epe", type=Finite(), default=DEFAULT_THRESHOLDS["max_median_epe"], show_default=True,
              help="Fail when an instance's (or the pooled) median flow EPE in px is above this.")
@click.option("--max-p95-epe", type=Finite(), default=DEFAULT_THRESHOLDS["max_p95_epe"], show_default=True,
              help="Fail when the 95th percentile flow EPE in px is above this.")
@click.option("--min-mask-iou", type=Finite(), default=DEFAULT_THRESHOLDS["min_mask_iou"], show_default=True,
              help="Fail when the mask IoU is below this.")
@click.option("--max-rho-bias", type=Finite(), default=DEFAULT_THRESHOLDS["max_rho_bias"], show_default=True,
              help="Fail when |mean(rho_dataset - rho_mitsuba)| is above this (+ 3x its own sample noise).")
@click.option("--rho-mae-margin", type=Finite(), default=DEFAULT_THRESHOLDS["rho_mae_margin"], show_default=True,
              help="Fail when the rho MAE (inliers) is above the MAE of sample noise alone x (1 + this) + "
                   "--rho-mae-tolerance.")
@click.option("--rho-mae-tolerance", type=Finite(), default=DEFAULT_THRESHOLDS["rho_mae_tolerance"],
              show_default=True, help="Absolute slack of the rho MAE check.")
@click.option("--max-rho-outliers", type=Finite(), default=DEFAULT_THRESHOLDS["max_rho_outliers"], show_default=True,
              help=f"Fail when more than this fraction of the pixels differ by over {RHO_OUTLIER_Z:g} sigma of noise.")
@click.option("--max-rho-mae", type=Finite(), default=None,
              help="Optional absolute cap on the rho MAE over all pixels (sample noise included) [default: off].")
@click.option("--dataset-rho-samples", type=click.IntRange(min=1), default=None,
              help="Samples per pixel of the dataset's rho [default: scene_rfa.json renderer.rho_samples].")
@click.option("--scope", type=click.Choice(["instance", "overall"]), default="instance", show_default=True,
              help="Apply the thresholds to every instance and the pooled numbers, or to the pooled ones only.")
@click.option("--rho-samples", "--rho-spp", "rho_spp", type=click.IntRange(min=0), default=1024, show_default=True,
              help="Mitsuba samples per pixel of its rho (the rho sample count, as in render and annotate); 0 skips "
                   "rho. --rho-spp is the older name.")
@click.option("--max-depth", type=int, default=16, show_default=True, help="Bounces of the refraction trace.")
@click.option("--tir", type=click.Choice(["stop", "reflect"]), default="stop", show_default=True,
              help="Total internal reflection in the trace: end the ray (invalid), as Cycles' Refraction BSDF "
                   "does in the dataset's code renders, or reflect it.")
@click.option("--variant", type=click.Choice(("auto",) + AUTO_VARIANTS), default="auto", show_default=True,
              help="Mitsuba variant; auto = cuda_ad_rgb when CUDA is present, else llvm_ad_rgb when a libLLVM >= 16 "
                   "is found, else scalar_rgb.")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
              help="Where Mitsuba runs: cpu (llvm_ad_rgb or scalar_rgb), cuda or optix (cuda_ad_rgb, which traces "
                   "with OptiX), auto (the GPU when present).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the rho sampler.")
@click.option("--quiet", is_flag=True, help="No progress bars (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def crosscheck_cmd(dataset, split, views, report, max_median_epe, max_p95_epe, min_mask_iou, max_rho_bias,
                   rho_mae_margin, rho_mae_tolerance, max_rho_outliers, max_rho_mae, dataset_rho_samples, scope,
                   rho_spp, max_depth, tir, variant, device, seed, quiet):
    """Rebuild every instance of DATASET in Mitsuba 3 and compare its flow, mask and rho with the dataset's.

    Reads only the dataset (camera.json, models, scene_gt, scene_camera, scene_rfa, flow/rho/mask). Prints a
    table, writes a JSON report and per-instance error heatmaps, and exits 1 when a threshold is passed.
    """
    from . import io

    report = report or Path(dataset) / "crosscheck.json"
    heat_dir = report.parent / f"{report.stem}_heatmaps"
    thresholds = {"max_median_epe": max_median_epe, "max_p95_epe": max_p95_epe, "min_mask_iou": min_mask_iou,
                  "max_rho_bias": max_rho_bias, "rho_mae_margin": rho_mae_margin,
                  "rho_mae_tolerance": rho_mae_tolerance, "max_rho_outliers": max_rho_outliers,
                  "max_rho_mae": max_rho_mae}
    with io.all_or_nothing(heat_dir):   # a refusal at any instance leaves no heatmap in the dataset
        rep = crosscheck_dataset(dataset, heat_dir, split, views, thresholds, scope=scope, rho_spp=rho_spp,
                                 max_depth=max_depth, tir=tir, variant=variant, seed=seed,
                                 rho_samples=dataset_rho_samples, device=device, progress=not quiet)
        io.write_json(report, rep)
    click.echo(report_table(rep))
    click.echo(f"crosscheck: wrote {report} and {len(rep['instances'])} heatmaps in {heat_dir}")
    if not rep["passed"]:
        click.echo("crosscheck: FAILED (thresholds: " + ", ".join(f"{k}={v}" for k, v in rep["thresholds"].items())
                   + ")", err=True)
        sys.exit(1)
    click.echo("crosscheck: passed")


@click.command("composite")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--background", required=True, type=click.Path(dir_okay=False), help="Background image (resized).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Folder for the composites.")
@click.option("--quiet", is_flag=True, help="No progress bar (batch logs); the summary line stays. TQDM_DISABLE=1 "
                                            "does the same.")
def composite_cmd(dataset, background, out, quiet):
    """Composite every instance's matte over a new background (TOM-Net: C = (1-m)B + m rho B(p + flow))."""
    from . import bop
    from .io import write_png
    from .progress import bar

    insts = dataset_instances(dataset)
    B = load_background(background, insts[0].width, insts[0].height)
    out = Path(out)
    for inst in bar(insts, enabled=not quiet, desc="composite", unit="inst"):
        m = bop.read_matte(inst)
        C = composite(B, m.flow, m.rho, m.mask)
        write_png(out / f"{inst.name.replace('/', '_')}.png", (np.clip(C, 0, 1) * 255 + 0.5).astype(np.uint8))
    click.echo(f"composited {len(insts)} instances over {background}; wrote {out}")


@click.command("validate")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--background", required=True, type=click.Path(dir_okay=False), help="Background image (resized).")
@click.option("--max-instances", type=click.IntRange(min=1), default=None, help="Check only the first N instances.")
@click.option("--rho-samples", type=click.IntRange(min=1), default=128, show_default=True,
              help="Cycles samples of the reference render (its noise bounds the PSNR).")
@click.option("--report", type=click.Path(dir_okay=False), default=None,
              help="JSON report (default: DATASET/validate.json).")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True, help=DEVICE_HELP)
@click.option("--quiet", is_flag=True, help="No progress bar (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def validate_cmd(dataset, background, max_instances, rho_samples, report, device, quiet):
    """Render each object over BACKGROUND in Blender; compare with the dataset matte's composite (PSNR, SSIM)."""
    from .io import write_json

    rows = validate(dataset, background, max_instances, rho_samples, device=device, progress=not quiet)
    for r in rows:
        click.echo(f"{r['split']} im {r['im_id']} inst {r['k']} obj {r['obj_id']}: PSNR {r['psnr_box']:.2f} dB "
                   f"(mask {r['psnr_mask']:.2f}), SSIM {r['ssim_box']:.4f}")
    mean_psnr = float(np.mean([r["psnr_box"] for r in rows]))
    mean_ssim = float(np.mean([r["ssim_box"] for r in rows]))
    report = Path(report) if report else Path(dataset) / "validate.json"
    write_json(report, {"background": str(background), "mean_psnr_box": mean_psnr, "mean_ssim_box": mean_ssim,
                        "instances": rows})
    click.echo(f"mean over {len(rows)} instances: PSNR {mean_psnr:.2f} dB, SSIM {mean_ssim:.4f} inside the "
               f"object boxes; wrote {report}")


@click.command("viz")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Sheet PNG (default: DATASET/contact_sheet.png).")
@click.option("--max-instances", type=click.IntRange(min=1), default=24, show_default=True,
              help="Rows (instances) on the sheet.")
def viz_cmd(dataset, out, max_instances):
    """Contact sheet per instance: RGB crop, flow colour wheel, rho, amodal and visible masks, xyz."""
    from .io import write_png

    sheet = contact_sheet(dataset, max_instances)
    out = Path(out) if out else Path(dataset) / "contact_sheet.png"
    write_png(out, sheet)
    rows = (sheet.shape[0] - HEADER_PX) // (128 + 4)
    click.echo(f"{rows} instance rows under a title row (columns: {', '.join(PANELS)}, the flow's colour key); "
               f"wrote {out}")


@click.command("configs")
def configs_cmd():
    """List the stock dataset configs (`render --config NAME`)."""
    from .config_tree import stock_config_lines

    click.echo("\n".join(stock_config_lines("dataset")))
