"""Accuracy benchmark: ADD(-S) and BOP AR of trained checkpoints on a dataset's test split, and the ablation table.

  # one checkpoint (default: the demo's)
  .venv/bin/python bench/accuracy.py --data demo_out/data --checkpoint demo_out/run/last.pt
  # the ablations and the geometric baseline: train each variant (or reuse OUT/VARIANT/last.pt), evaluate, tabulate
  .venv/bin/python bench/accuracy.py --data demo_out/data --ablations --iterations 3000 --out runs/ablations
  # learning curves: every DIR/itN.pt of one or more runs (e.g. copies of last.pt taken during training)
  .venv/bin/python bench/accuracy.py --data DATA --snapshots full=RUN/snaps --snapshots geometric=RUN2/snaps

Writes OUT/accuracy.{md,json} (the table; OUT/curve.{md,json,png} for --snapshots) beside each variant's
evaluation (OUT/VARIANT/eval/), and prints whether the paper's ordering holds: full > without compositing > without
flow, and refractive > geometric.
Not a test: numbers depend on the data and the training budget.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# name -> ablation flags of `reflow6d train --ablation` (reflow6d.train.ABLATIONS)
VARIANTS = {
    "full": (),
    "no_composite": ("no_composite",),
    "no_flow": ("no_flow",),
    "no_rho": ("no_rho",),
    "geometric": ("geometric",),
}
# (better, worse) pairs the paper reports (ReFlow6D, RA-L 2024, Trans32K-6D ablation; refractive vs GDR-Net)
PAPER_ORDER = [("full", "no_composite"), ("no_composite", "no_flow"), ("full", "geometric")]


def row(name: str, m: dict, train_s: float | None) -> dict:
    return {"variant": name, "ADD(-S) 0.1d": m["ADD(-S)"]["0.1"], "ADD(-S) 0.05d": m["ADD(-S)"]["0.05"],
            "ADD(-S) 0.02d": m["ADD(-S)"]["0.02"], "AR": m["AR"], "AR_VSD": m["AR_VSD"],
            "AR_MSSD": m["AR_MSSD"], "AR_MSPD": m["AR_MSPD"], "keypoint MAE px": m["keypoint_mae_px"]["mean"],
            "re median deg": m["re_deg"]["median"], "te median mm": m["te_mm"]["median"],
            "tz median mm": m["tz_mm"]["median"] if "tz_mm" in m else None,
            "targets": m["n_targets"], "train s": train_s}


def table(rows: list[dict]) -> str:
    keys = list(rows[0])
    pct = {"ADD(-S) 0.1d", "ADD(-S) 0.05d", "ADD(-S) 0.02d", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"}

    def fmt(k, v):
        if v is None:
            return "-"
        if k in pct:
            return f"{100 * v:.1f}"
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(k, r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def ordering(rows: list[dict], key: str = "ADD(-S) 0.1d") -> list[str]:
    by = {r["variant"]: r[key] for r in rows}
    out = []
    for a, b in PAPER_ORDER:
        if a in by and b in by and by[a] is not None and by[b] is not None:
            verdict = "holds" if by[a] > by[b] else "does NOT hold"
            out.append(f"{a} > {b} on {key}: {100 * by[a]:.1f} vs {100 * by[b]:.1f} -> {verdict}")
    return out


def snapshot_files(folder: Path) -> list[tuple[int, Path]]:
    """(iteration, path) of folder/itN.pt, by iteration."""
    from matting_render.errors import InputError

    found = sorted((int(p.stem[2:]), p) for p in folder.glob("it*.pt") if p.stem[2:].isdigit())
    if not found:
        raise InputError(folder, "no itN.pt snapshots in this folder")
    return found


def plot_curve(points: dict[str, list[tuple[int, float, float]]], png: Path) -> None:
    """ADD(-S) at 0.1 d (solid) and AR (dashed) in % against iteration, one colour per run."""
    from reflow6d.plots import Series, line_plot

    series = []
    for j, (name, pts) in enumerate(points.items()):
        ar = [p for p in pts if p[2] is not None]   # AR is None where VSD was skipped: join the others
        series += [Series(f"{name}: ADD(-S) 0.1d", [p[0] for p in pts], [100 * p[1] for p in pts], color=j,
                          width=2, markers=True),
                   Series(f"{name}: AR", [p[0] for p in ar], [100 * p[2] for p in ar], color=j, dashed=True,
                          width=2, markers=True)]
    line_plot(png, series, ylabel="recall (%)", x_range=(0, None), y_range=(0, 100))


@click.command()
@click.option("--data", default="demo_out/data", show_default=True, type=click.Path(path_type=Path),
              help="BOP dataset folder with a test split.")
@click.option("--split", default="test", show_default=True)
@click.option("--checkpoint", multiple=True, type=click.Path(path_type=Path),
              help="Checkpoint(s) to evaluate (NAME=PATH or PATH); default demo_out/run/last.pt (made by make demo).")
@click.option("--ablations", is_flag=True, help="Train and evaluate every variant (full, no_composite, no_flow, "
                                                "no_rho, geometric).")
@click.option("--variants", default=",".join(VARIANTS), show_default=True, help="Subset for --ablations.")
@click.option("--config", default="configs/train/reflow6d.yaml", show_default=True, help="Training config.")
@click.option("--iterations", type=int, default=None, help="Training iterations per variant (config default).")
@click.option("--obj", "objs", multiple=True, help="Object(s) to train on (default: every model).")
@click.option("--device", default=None, help="Training device (auto: CUDA when present); --snapshots "
                                            "evaluates on it too (default cpu).")
@click.option("--retrain", is_flag=True, help="Retrain variants that already have OUT/VARIANT/last.pt.")
@click.option("--snapshots", multiple=True, metavar="NAME=DIR",
              help="Learning curve: evaluate every DIR/itN.pt (repeatable, one per run); snapshots evaluated "
                   "by an earlier call (OUT/NAME/itN/metrics.json newer than the file) are reused.")
@click.option("--no-vsd", is_flag=True, help="Skip VSD (faster; AR is then not reported).")
@click.option("--out", default="runs/bench_accuracy", show_default=True, type=click.Path(path_type=Path))
def main(data, split, checkpoint, ablations, variants, config, iterations, objs, device, retrain, snapshots, no_vsd,
         out):
    from matting_render.errors import InputError
    from reflow6d.evaluate import evaluate_checkpoint

    try:
        if snapshots:
            curve(data, split, snapshots, not no_vsd, out, device or "cpu")
            return
        runs = []   # (name, checkpoint, train seconds)
        if ablations:
            from reflow6d.train import apply_ablations, load_config, train

            for name in [v.strip() for v in variants.split(",") if v.strip()]:
                if name not in VARIANTS:
                    raise InputError("--variants", f"unknown variant {name} (known: {', '.join(VARIANTS)})")
                run_dir = out / name
                ckpt = run_dir / "last.pt"
                secs = None
                if retrain or not ckpt.is_file():
                    cfg = apply_ablations(load_config(config), VARIANTS[name])
                    if iterations is not None:
                        cfg.train.iterations = iterations
                    if device is not None:
                        cfg.train.device = device
                    click.echo(f"[{name}] training -> {run_dir}")
                    t0 = time.perf_counter()
                    ckpt = Path(train(data, list(objs), cfg, run_dir)["checkpoint"])
                    secs = time.perf_counter() - t0
                runs.append((name, ckpt, secs))
        else:
            for c in checkpoint or (Path("demo_out/run/last.pt"),):
                name, sep, path = str(c).partition("=")
                if not sep:                      # plain PATH: named after its run folder
                    name, path = Path(c).parent.name or "run", str(c)
                runs.append((name, Path(path), None))

        rows = []
        for name, ckpt, secs in runs:
            click.echo(f"[{name}] evaluating {ckpt} on {data}/{split}")
            m, paths = evaluate_checkpoint(data, split, ckpt, out / name / "eval", method=name.replace("_", "-"),
                                           vsd=not no_vsd)
            rows.append(row(name, m, secs))
            ar = "-" if m["AR"] is None else f"{100 * m['AR']:.1f}"
            click.echo(f"[{name}] ADD(-S) 0.1d {100 * m['ADD(-S)']['0.1']:.1f}  AR {ar}  ({paths['metrics_md']})")
    except InputError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)

    md = f"Accuracy on `{data}` / {split} (recalls in %).\n\n" + table(rows)
    checks = ordering(rows)
    if checks:
        md += "\nPaper's ordering (ADD(-S) at 0.1 d):\n" + "".join(f"- {c}\n" for c in checks)
    out.mkdir(parents=True, exist_ok=True)
    (out / "accuracy.md").write_text(md)
    (out / "accuracy.json").write_text(json.dumps({"data": str(data), "split": split, "rows": rows,
                                                   "ordering": checks}, indent=2) + "\n")
    click.echo(md)
    click.echo(f"wrote {out / 'accuracy.md'} and {out / 'accuracy.json'}")


def curve(data, split, snapshots, vsd: bool, out: Path, device: str = "cpu") -> None:
    from matting_render.errors import InputError
    from reflow6d.evaluate import evaluate_checkpoint

    points, rows = {}, []
    for spec in snapshots:
        name, sep, folder = spec.partition("=")
        if not sep:
            raise InputError(spec, "--snapshots takes NAME=DIR")
        points[name] = []
        for it, ckpt in snapshot_files(Path(folder)):
            ev = out / name / f"it{it}"
            done = ev / "metrics.json"
            fresh = done.is_file() and done.stat().st_mtime > ckpt.stat().st_mtime
            cached = json.loads(done.read_text()) if fresh else None
            same = cached is not None and (cached.get("dataset"), cached.get("split"), cached.get("checkpoint")) == (
                Path(data).name, split, str(ckpt))
            if same and (cached["AR"] is not None or not vsd):
                m = cached   # this snapshot on this data, evaluated by an earlier call: reuse
            else:
                m, _ = evaluate_checkpoint(data, split, ckpt, ev, method=name.replace("_", "-"), vsd=vsd,
                                           n_overlays=0, device=device, progress=False)
            rows.append(dict(row(name, m, None), iteration=it))
            points[name].append((it, m["ADD(-S)"]["0.1"], m["AR"]))
            ar = "-" if m["AR"] is None else f"{100 * m['AR']:.1f}"
            click.echo(f"[{name} it {it}] ADD(-S) 0.1d {100 * m['ADD(-S)']['0.1']:.1f}  AR {ar}")
    for r in rows:
        r.pop("train s")
        r["variant"] = f"{r['variant']} @ {r.pop('iteration')}"
    out.mkdir(parents=True, exist_ok=True)
    md = f"Learning curve on `{data}` / {split} (recalls in %).\n\n" + table(rows)
    (out / "curve.md").write_text(md)
    (out / "curve.json").write_text(json.dumps({"data": str(data), "split": split, "rows": rows}, indent=2) + "\n")
    plot_curve(points, out / "curve.png")
    click.echo(md)
    click.echo(f"wrote {out / 'curve.md'}, {out / 'curve.json'} and {out / 'curve.png'}")


if __name__ == "__main__":
    main()
