"""The click commands of `reflow6d train`, `evaluate` and `pack` (reflow6d.cli imports them lazily). The work is
in train.py, evaluate.py and packer.py, which import without click (reflow6d.learner runs them without it)."""
from __future__ import annotations

import os
from pathlib import Path

import click

from matting_render.cli import Finite
from matting_render.errors import InputError

from .boxes import box_comparison, box_folder, check_box_noise
from .config import ABLATIONS, RGB_CODECS, apply_ablations, check, load_config
from .evaluate import evaluate_checkpoint, evaluate_pack
from .predict import MIN_BOX_PX, predict_image
from .train import plan_runs, run_summary, train


@click.command("train")
@click.option("--data", "data_root", required=True, type=click.Path(),
              help="BOP dataset folder with mattes, or a pack file (`reflow6d pack`).")
@click.option("--obj", "objs", multiple=True, help="Object name or id (repeatable); default: every model.")
@click.option("--config", "config_path", default="configs/train/reflow6d.yaml", show_default=True, type=click.Path(),
              help="YAML config (model, data, loss, train sections, optional base: FILE; docs/CONFIG.md).")
@click.option("--out", "out_dir", required=True, type=click.Path(), help="Run folder (last.pt, log.csv, curves.png).")
@click.option("--iterations", type=int, default=None, help="Override train.iterations.")
@click.option("--batch-size", type=int, default=None, help="Override train.batch_size.")
@click.option("--device", default=None, help="auto (CUDA when present), cpu, cuda or cuda:N.")
@click.option("--seed", type=int, default=None, help="Override train.seed.")
@click.option("--resume/--no-resume", default=False, help="Continue from OUT/last.pt (model, optimiser, iteration).")
@click.option("--ablation", multiple=True, type=click.Choice(ABLATIONS),
              help="no_flow, no_rho, no_composite, or geometric (GDR-Net xyz baseline); repeatable.")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override any config value (parsed as YAML; checked like the file's).")
@click.option("--per-object", is_flag=True,
              help="Train one model per object (as the authors' ReFlow6D code does) into OUT/<object name>/; "
                   "default: one class-aware model for all objects (GDRNPP).")
@click.option("--stop-at", type=click.IntRange(min=1), default=None, metavar="N",
              help="Stop after iteration N of the train.iterations schedule (checkpoint written); a later "
                   "--resume continues the same schedule.")
@click.option("--quiet", is_flag=True, help="No progress bars (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def train_cmd(data_root, objs, config_path, out_dir, iterations, batch_size, device, seed, resume, ablation,
              overrides, per_object, stop_at, quiet):
    """Train ReFlow6D on one or several objects of a BOP folder with refractive mattes."""
    options = {"--iterations": ("train.iterations", iterations), "--batch-size": ("train.batch_size", batch_size),
               "--device": ("train.device", device), "--seed": ("train.seed", seed)}
    settings = [(f"{opt} {value}", key, value) for opt, (key, value) in options.items() if value is not None]
    cfg = apply_ablations(load_config(config_path, overrides, settings), ablation)
    if ablation:
        check(cfg, " ".join(f"--ablation {a}" for a in ablation))
    from matting_render.io import all_or_nothing

    for obj_specs, run_dir in plan_runs(data_root, objs, out_dir, per_object):
        # a run that fails before its first checkpoint (a full disk) leaves nothing; after it, what --resume needs
        with all_or_nothing(run_dir, unless=Path(run_dir) / "last.pt"):
            res = train(data_root, obj_specs, cfg, run_dir, resume=resume, progress=not quiet, stop_at=stop_at)
        if int(os.environ.get("RANK", "0")) == 0:
            for line in run_summary(res, run_dir):
                click.echo(line)


@click.command("evaluate")
@click.option("--data", "data", required=True, type=click.Path(path_type=Path),
              help="BOP dataset folder (models/, SPLIT/, camera.json, test_targets_bop19.json), or a pack file "
                   "(`reflow6d pack`: its test crops, GT boxes; --split, --targets, --overlays do not apply).")
@click.option("--split", default="test", show_default=True, help="Split folder to evaluate.")
@click.option("--checkpoint", required=True, multiple=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Trained ReFlow6D checkpoint (.pt); its objects must match the dataset's models_info.json "
                   "and objects.yaml (checkpoints that predate the check only get a warning). Repeatable: one "
                   "checkpoint per object, as `reflow6d train --per-object` writes them.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: metrics.json, metrics.md, the BOP results CSV, overlays/.")
@click.option("--detections", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="BOP detections JSON to take the boxes from (default: the GT visible boxes).")
@click.option("--box-noise", "box_noise", type=Finite(min=0), multiple=True, metavar="SIGMA",
              help="Jitter the GT visible boxes like a detector's, as the paper evaluates on detections: centre "
                   "shifted by N(0, SIGMA) of the box size per axis, each side scaled by exp(N(0, SIGMA)), "
                   "clipped to the image (a box left empty is a missed detection); 0: the GT boxes. Repeatable: "
                   "with several values each is evaluated into its own subfolder of OUT (gt_boxes/, "
                   "box_noise_SIGMA/) and OUT/boxes.md compares them; with one, OUT holds its files. Not with "
                   "--detections.")
@click.option("--box-seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of --box-noise: the same seed gives the same boxes (every SIGMA scales the same draws).")
@click.option("--method", default="reflow6d", show_default=True, help="METHOD part of METHOD_DATASET-test.csv.")
@click.option("--device", default="auto", show_default=True,
              help="Torch device for the network: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N.")
@click.option("--runtime", type=click.Choice(["auto", "torch", "onnx"]), default="auto", show_default=True,
              help="The network in ONNX Runtime (onnx), PyTorch (torch) or auto, as `reflow6d predict --runtime`.")
@click.option("--targets", "targets_filename", default="test_targets_bop19.json", show_default=True,
              help="Targets file in the dataset folder (used for split 'test').")
@click.option("--no-vsd", is_flag=True, help="Skip VSD (no depth renders); AR_VSD and AR are then not reported.")
@click.option("--overlays", "n_overlays", default=20, show_default=True, help="Number of overlay images to write.")
@click.option("--quiet", is_flag=True, help="No progress bars (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def evaluate_cmd(data, split, checkpoint, out, detections, box_noise, box_seed, method, device, runtime,
                 targets_filename, no_vsd, n_overlays, quiet):
    """Run ReFlow6D on a split and score it with the BOP toolkit's metrics (AR, ADD(-S), keypoint MAE)."""
    noises = list(dict.fromkeys(float(x) for x in box_noise)) or [0.0]
    check_box_noise(detections, noises)
    from .pack import is_pack

    if is_pack(data):
        if detections or any(noises):
            raise InputError(data, "a pack holds the crops of the GT visible boxes: --detections and --box-noise "
                                   "need the dataset folder")
        _, paths = evaluate_pack(data, list(checkpoint), out, method, device, not no_vsd, progress=not quiet,
                                 runtime=runtime)
        click.echo(paths["metrics_md"].read_text())
        click.echo(f"wrote {paths['metrics_json']}, {paths['metrics_md']}, {paths['csv']}")
        return
    kw = {"detections": detections, "method": method, "device": device, "runtime": runtime,
          "targets_filename": targets_filename, "vsd": not no_vsd, "n_overlays": n_overlays, "box_seed": box_seed,
          "progress": not quiet}
    if len(noises) == 1:
        _, paths = evaluate_checkpoint(data, split, list(checkpoint), out, box_noise=noises[0], **kw)
        click.echo(paths["metrics_md"].read_text())
        click.echo(f"wrote {paths['metrics_json']}, {paths['metrics_md']}, {paths['csv']} and "
                   f"{len(paths['overlays'])} overlays in {Path(out) / 'overlays'}")
        return
    from matting_render.io import all_or_nothing, atomic_target

    rows, md = [], Path(out) / "boxes.md"
    with all_or_nothing(out):    # a refusal at the second setting removes the first's files too
        for noise in noises:
            m, _ = evaluate_checkpoint(data, split, list(checkpoint), Path(out) / box_folder(noise),
                                       box_noise=noise, **kw)
            rows.append((noise, m))
        with atomic_target(md) as tmp:
            tmp.write_text(box_comparison(rows))
    click.echo(md.read_text())
    click.echo(f"wrote {md} and, per setting, metrics.json, metrics.md, the results CSV and overlays in "
               + ", ".join(str(Path(out) / box_folder(n)) for n in noises))


@click.command("pack")
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The pack file to write (.npz).")
@click.option("--obj", "objs", multiple=True, help="Object name or id (repeatable); default: every model.")
@click.option("--config", "config_path", default="configs/train/reflow6d.yaml", show_default=True, type=click.Path(),
              help="Training config whose data section shapes the crops (input_res, pad_scale, dzi_*, bbox_type, "
                   "min_visib, split); training from the pack must agree with it.")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE", help="Override a config value.")
@click.option("--test-split", default="test", show_default=True,
              help="Split whose GT-box crops `evaluate --data FILE` scores; '' for none.")
@click.option("--targets", "targets_filename", default="test_targets_bop19.json", show_default=True,
              help="Targets file in the dataset folder (used for split 'test').")
@click.option("--rgb", "codec", type=click.Choice(RGB_CODECS), default="png", show_default=True,
              help="How crops' RGB is stored: png (exact), jpeg (quality 95, smaller, not exact).")
@click.option("--quiet", is_flag=True, help="No progress bars (batch logs); the summary lines stay. TQDM_DISABLE=1 "
                                            "does the same.")
def pack_cmd(dataset, out, objs, config_path, overrides, test_split, targets_filename, codec, quiet):
    """Pack a dataset's training and test crops into one compressed file that `train --data FILE` and
    `evaluate --data FILE` read as they read the folder (docs/MODEL.md, the learner on a GPU)."""
    from .packer import write_pack

    cfg = load_config(config_path, overrides)
    meta = write_pack(dataset, cfg, out, objs, test_split, codec, targets_filename, progress=not quiet)
    mb = out.stat().st_size / 2 ** 20
    click.echo(f"wrote {out} ({mb:.1f} MiB): {meta['train']['n']} training windows of {meta['train']['split']}, "
               f"{meta['test']['n']} test crops of {meta['test']['split'] or 'no split'}, objects {meta['obj_ids']}, "
               f"input_res {cfg.data.input_res}, RGB {codec}")


@click.command("predict")
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Trained ReFlow6D checkpoint (.pt).")
@click.option("--image", required=True, type=click.Path(dir_okay=False, path_type=Path), help="RGB image.")
@click.option("--camera", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Intrinsics: BOP camera.json (fx, fy, cx, cy) or {\"cam_K\": [9 numbers]}.")
@click.option("--bbox", default=None,
              help=f"One box x,y,w,h in pixels (with --obj unless the model has one object); it must overlap the "
                   f"image by at least {MIN_BOX_PX} px each way.")
@click.option("--detections", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="BOP detections JSON of this image (bbox, category_id, score).")
@click.option("--obj", default=None,
              help="Object name (as the checkpoint stores it) or id of --bbox, or a filter on --detections.")
@click.option("--models-info", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The dataset's models_info.json: the checkpoint's objects are checked against it (ids and "
                   "models_info entries) and each object's 3D box is drawn. Without it nothing can be checked "
                   "(the image alone does not say which objects it shows) and the model axes are drawn.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: poses.json and overlay.png.")
@click.option("--device", default="auto", show_default=True,
              help="Torch device for the network: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N.")
@click.option("--runtime", type=click.Choice(["auto", "torch", "onnx"]), default="auto", show_default=True,
              help="onnx: the network exported to ONNX (on first use, into CHECKPOINT.<hash>.onnx beside the "
                   "checkpoint) and run by ONNX Runtime, CPU only; torch: PyTorch eager; auto: onnx on the CPU, "
                   "else torch. Outputs agree to 1e-4; onnx is the faster on the CPU (bench/infer_speed.py).")
def predict_cmd(checkpoint, image, camera, bbox, detections, obj, models_info, out, device, runtime):
    """Estimate the 6D pose (R, t in mm, OpenCV camera) of each boxed object in one RGB image."""
    poses, n, overlay = predict_image(checkpoint, image, camera, bbox, detections, obj, models_info, out, device,
                                      runtime)
    click.echo(f"wrote {poses} ({n} poses) and {overlay}")


@click.command("demo")
@click.option("--out", "out", default="demo_out", show_default=True, type=click.Path(file_okay=False),
              help="Working folder (dataset, run).")
@click.option("--report", "report", default="demo_report", show_default=True, type=click.Path(file_okay=False),
              help="Report folder (index.md and pictures).")
@click.option("--iterations", type=int, default=1500, show_default=True, help="Training iterations.")
@click.option("--views", type=int, default=None, help="Images per split (default: configs/datasets/demo.yaml).")
def demo_cmd(out, report, iterations, views):
    """Run the whole pipeline on the demo dataset and write a report with pictures (make demo)."""
    from .demo import run_demo

    run_demo(out, report, iterations, views)


@click.command("configs")
def configs_cmd():
    """List the stock training configs (`train --config NAME`)."""
    from matting_render.config_tree import stock_config_lines

    click.echo("\n".join(stock_config_lines("train")))


@click.command("export")
@click.argument("checkpoint", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The weights-only file to write (.pt).")
def export_cmd(checkpoint, out):
    """Write a weights-only copy of a checkpoint (config, objects, weights; no optimiser, data stream or EMA)
    that `evaluate` and `predict` read as they read the checkpoint; `train --resume` needs the full one."""
    from .checkpoint import export_checkpoint

    export_checkpoint(checkpoint, out)
    mib = lambda p: p.stat().st_size / 2 ** 20  # noqa: E731
    click.echo(f"wrote {out} ({mib(out):.1f} MiB; {checkpoint}: {mib(checkpoint):.1f} MiB)")
