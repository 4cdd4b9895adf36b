"""The paper's ablation, powered (issue 15): full, no_composite, no_flow, no_rho and geometric, several seeds each,
on configs/datasets/ablation.yaml's data, scored on `test` (the training distribution) and `test_shift` (the same
objects in front of held-out photos, configs/datasets/ablation_shift.yaml). Resumable across sittings: a ledger of
finished runs (bench/results/ablation.json: metrics, per-target scores, config hash, seed) is read first, finished
runs are skipped, an unfinished one continues from its last checkpoint (train.ckpt_every iterations apart).

    .venv/bin/python bench/ablation.py            # render what is missing, pack, train and score what is missing
    .venv/bin/python bench/ablation.py --report   # tables, plot and verdicts from the ledger alone (docs/ACCURACY.md)
    .venv/bin/python bench/ablation.py --only full/seed0   # one run

Needs scikit-image for the held-out photos (`make setup-dev`). Protocol, scale and why: docs/ACCURACY.md.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench.accuracy import VARIANTS  # noqa: E402

LEDGER = REPO / "bench" / "results" / "ablation.json"
DATA, SHIFT, PHOTOS = REPO / "data" / "ablation", REPO / "data" / "ablation_shift", REPO / "data" / "heldout_photos"
RUNS = REPO / "runs" / "ablation"
MODEL_CONFIG = REPO / "configs" / "train" / "ablation_model.yaml"
DATASETS = REPO / "configs" / "datasets"
DATA_CONFIGS = ("ablation.yaml", "ablation_shift.yaml")
SEEDS = (0, 1)
SPLITS = {"test": (DATA, "test"), "test_shift": (SHIFT, "test")}
# scikit-image's bundled colour photos (skimage.data): people, animals, food, machines, space, microscopy
PHOTOS_OF = {"astronaut": lambda d: d.astronaut(), "chelsea": lambda d: d.chelsea(), "coffee": lambda d: d.coffee(),
             "rocket": lambda d: d.rocket(), "motorcycle_left": lambda d: d.stereo_motorcycle()[0],
             "motorcycle_right": lambda d: d.stereo_motorcycle()[1], "hubble": lambda d: d.hubble_deep_field(),
             "ihc": lambda d: d.immunohistochemistry(), "retina": lambda d: d.retina()}
# ReFlow6D (RA-L 2024) on Trans32K-6D, ADD(-S) 0.1d: table 3 and GDR-Net's row of its comparison
PAPER_ADDS = {"full": 93.2, "no_composite": 90.5, "no_flow": 80.3, "no_rho": 93.0, "geometric": 84.6}
# The paper's claims: (better, worse, what it says)
CLAIMS = [("full", "no_composite", "the compositing loss helps (93.2 against 90.5)"),
          ("full", "no_flow", "the refractive flow matters most (93.2 against 80.3)"),
          ("full", "geometric", "the refractive intermediate beats GDR-Net's geometric one (93.2 against 84.6)")]
# ... and claims of no difference: rho adds little (93.2 against 93.0). Here no_rho also drops the compositing loss
# (it needs rho; docs/MODEL.md), so rho alone is no_composite against no_rho (neither has that loss).
NEAR_CLAIMS = [("full", "no_rho", "rho adds little (93.2 against 93.0; no_rho here also lacks the compositing loss)"),
               ("no_composite", "no_rho", "rho alone adds little (no_composite against no_rho: neither has the "
                                          "compositing loss)")]
# "no difference" holds when the interval lies within +-2.7 points: the smallest difference the paper reports as an
# effect (the compositing loss, 93.2 against 90.5)
NEAR_MARGIN = 0.027
BOOTSTRAP = 2000


def fail(message: str):
    """One line on stderr and exit 2, as the project's commands do."""
    print(message, file=sys.stderr)
    raise SystemExit(2)


def py(*args, **kw) -> None:
    """A project command in this venv; a failure stops the study with its last line."""
    r = subprocess.run([sys.executable, *map(str, args)], cwd=REPO, **kw)
    if r.returncode != 0:
        fail(f"error: {' '.join(map(str, args[:3]))} ... failed (exit {r.returncode})")


# ------------------------------------------------------------------------------------------------------ data
def write_photos() -> None:
    """The held-out photos as PNG files (training never sees them: its backgrounds are procedural)."""
    if PHOTOS.is_dir() and len(list(PHOTOS.glob("*.png"))) == len(PHOTOS_OF):
        return
    try:
        from skimage import data
    except ImportError:
        fail("error: scikit-image: not installed; `make setup-dev` installs the dev dependencies")
    import cv2

    PHOTOS.mkdir(parents=True, exist_ok=True)
    for name, photo in PHOTOS_OF.items():
        img = photo(data)
        cv2.imwrite(str(PHOTOS / f"{name}.png"), np.ascontiguousarray(img[..., :3][..., ::-1]))


def prepare_data() -> Path:
    """Render both datasets (what is missing), then pack the training split; returns the pack."""
    write_photos()
    for cfg, out in ((DATASETS / "ablation.yaml", DATA), (DATASETS / "ablation_shift.yaml", SHIFT)):
        py("-m", "matting_render.cli", "render", "--config", cfg, "--out", out, "--resume")
    return ensure_pack(DATA, RUNS / "train.npz", MODEL_CONFIG)


def ensure_pack(data: Path, pack: Path, model_config: Path) -> Path:
    """The training split of `data` packed into `pack` (`reflow6d pack`), unless it is there already."""
    if not pack.is_file():
        pack.parent.mkdir(parents=True, exist_ok=True)
        py("-m", "reflow6d.cli", "pack", data, "--out", pack, "--config", model_config)
    return pack


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def run_config(variant: str, seed: int, iterations: int | None) -> dict:
    """The training config of a run as `reflow6d train` resolves it (the base chain of the model config, the seed,
    the variant's switches): what its checkpoint stores."""
    from reflow6d.config import apply_ablations, load_config

    settings = [("--seed", "train.seed", seed), ("--device", "train.device", "cpu")]
    if iterations:
        settings.append(("--iterations", "train.iterations", iterations))
    return apply_ablations(load_config(MODEL_CONFIG, (), settings), VARIANTS[variant]).to_dict()


def run_hash(variant: str, seed: int, pack_hash: str, iterations: int | None) -> str:
    """What makes a run: its resolved training config (every key of the base chain, the variant, seed and
    iterations), the training pack and the two rendered datasets' configs."""
    text = json.dumps({"config": run_config(variant, seed, iterations), "pack": pack_hash,
                       "data": [(DATASETS / f).read_text() for f in DATA_CONFIGS]}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------------ ledger
def read_ledger() -> dict:
    return json.loads(LEDGER.read_text()) if LEDGER.is_file() else {"runs": {}}


def write_ledger(ledger: dict) -> None:
    tmp = LEDGER.with_suffix(".tmp")
    tmp.write_text(json.dumps(ledger, indent=1) + "\n")
    os.replace(tmp, LEDGER)      # a kill never leaves half a ledger


def below(error, threshold) -> bool:
    """error < threshold; metrics.json writes BOP's infinite errors (poses whose spheres do not overlap) as null."""
    return error is not None and error < threshold


def target_scores(metrics: dict) -> list[dict]:
    """Per target (one GT of one image): AR and its three parts, ADD(-S) 0.1d, re, te (BOP's definitions; a
    target without an estimate scores 0)."""
    from reflow6d import metrics as M

    out = []
    for p in metrics["instances"]:
        key = f"{p['im_id']}/{p['gt_id']}"
        if p["est_id"] < 0:
            out.append({"key": key, "AR": 0.0, "AR_VSD": 0.0, "AR_MSSD": 0.0, "AR_MSPD": 0.0, "ADD(-S)": 0.0,
                        "re_deg": None, "te_mm": None})
            continue
        vsd = float(np.mean([[below(e, th) for th in M.VSD_THRESHOLDS] for e in p["vsd"]]))
        mssd = float(np.mean([below(p["mssd_norm"], th) for th in M.MSSD_THRESHOLDS]))
        mspd = float(np.mean([below(p["mspd_norm"], th) for th in M.MSPD_THRESHOLDS]))
        out.append({"key": key, "AR": (vsd + mssd + mspd) / 3, "AR_VSD": vsd, "AR_MSSD": mssd, "AR_MSPD": mspd,
                    "ADD(-S)": float(below(p["ad_norm"], 0.1)), "re_deg": p["re_deg"], "te_mm": p["te_mm"]})
    return out


def summary(metrics: dict) -> dict:
    return {"AR": metrics["AR"], "AR_VSD": metrics["AR_VSD"], "AR_MSSD": metrics["AR_MSSD"],
            "AR_MSPD": metrics["AR_MSPD"], "ADD(-S) 0.1d": metrics["ADD(-S)"]["0.1"],
            "re_median_deg": metrics["re_deg"]["median"], "te_median_mm": metrics["te_mm"]["median"],
            "targets": metrics["n_targets"]}


def training_seconds(log_csv: Path, fallback: float) -> float:
    """The run's own clock from log.csv (sitting_seconds of its rows); `fallback` when it has no time."""
    import csv

    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    return sitting_seconds(rows) if any(r.get("time_s") for r in rows) else fallback


def sitting_seconds(rows) -> float:
    """Training seconds of log.csv rows: time_s restarts at each sitting (--resume appends), so the sum of each
    sitting's last time_s (the wall time of one call alone would miss what earlier sittings trained)."""
    times = [float(r["time_s"]) for r in rows if r.get("time_s")]
    return sum(a for a, b in zip(times, times[1:] + [0.0]) if b < a)


def do_run(name: str, variant: str, seed: int, pack: Path, config_hash: str, iterations: int | None) -> dict:
    """Train (continuing from the run's last checkpoint) and score one run; its ledger record."""
    out = RUNS / name.replace("/", "_")
    marker = out / "run_hash"
    if out.exists() and (not marker.is_file() or marker.read_text().strip() != config_hash):
        print(f"{name}: {out} was trained with another config; starting it anew", flush=True)
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(config_hash + "\n")
    t0 = time.perf_counter()
    args = ["-m", "reflow6d.cli", "train", "--data", pack, "--config", MODEL_CONFIG, "--out", out, "--seed", seed,
            "--device", "cpu"] + [a for f in VARIANTS[variant] for a in ("--ablation", f)]
    if iterations:
        args += ["--iterations", iterations]
    if (out / "last.pt").is_file():
        args.append("--resume")
    py(*args)
    train_s = training_seconds(out / "log.csv", time.perf_counter() - t0)
    rec = {"variant": variant, "seed": seed, "config_hash": config_hash, "train_s": train_s, "splits": {},
           "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}}
    for split, (root, sub) in SPLITS.items():
        ev = out / f"eval_{split}"
        py("-m", "reflow6d.cli", "evaluate", "--data", root, "--split", sub, "--checkpoint", out / "last.pt",
           "--out", ev, "--device", "cpu", "--overlays", 4)
        m = json.loads((ev / "metrics.json").read_text())
        rec["splits"][split] = {"summary": summary(m), "targets": target_scores(m)}
    return rec


# ------------------------------------------------------------------------------------------------------ report
def score_matrix(runs: list[dict], split: str, key: str, keys: list[str]) -> np.ndarray:
    """(seeds, targets): a variant's per-target metric, in the order of `keys` (every variant's and seed's targets
    must be those)."""
    rows = []
    for r in runs:
        scores = {t["key"]: t[key] for t in r["splits"][split]["targets"]}
        if sorted(scores) != keys:
            fail(f"error: {LEDGER}: {r['variant']}/seed{r['seed']} was scored on other {split} targets than "
                 "the first run of the ledger")
        rows.append([scores[k] for k in keys])
    return np.array(rows, float)


class Bootstrap:
    """Two-level resampling, drawn once for the whole report: seeds with replacement (training randomness), then
    targets with replacement per split, the same draw for every variant (paired targets). Where every variant
    has the same seeds, a seed number is drawn for all variants at once (the same seed gives every variant the
    same initialisation and data order: paired seeds); else each variant draws its own. A variant's seeds serve
    both splits (the same trained models score both)."""

    def __init__(self, done: dict, rng, n: int = BOOTSTRAP):
        self.done = done
        first = next(iter(done.values()))[0]
        self.keys = {split: sorted(t["key"] for t in first["splits"][split]["targets"]) for split in SPLITS}
        seed_sets = {tuple(sorted(r["seed"] for r in rs)) for rs in done.values()}
        if len(seed_sets) == 1:
            (seeds,) = seed_sets
            shared = rng.integers(0, len(seeds), size=(n, len(seeds)))
            self.seeds = {v: shared for v in done}
        else:
            self.seeds = {v: rng.integers(0, len(rs), size=(n, len(rs))) for v, rs in done.items()}
        self.targets = {split: rng.integers(0, len(k), size=(n, len(k))) for split, k in self.keys.items()}

    def matrix(self, variant: str, split: str, key: str) -> np.ndarray:
        rs = sorted(self.done[variant], key=lambda r: r["seed"])
        return score_matrix(rs, split, key, self.keys[split])

    def mean(self, variant: str, split: str, key: str) -> float:
        return float(self.matrix(variant, split, key).mean())

    def means(self, variant: str, split: str, key: str) -> np.ndarray:
        """(n,) the variant's mean metric in each resampled world."""
        per_target = self.matrix(variant, split, key)[self.seeds[variant]].mean(1)      # (n, targets)
        return np.take_along_axis(per_target, self.targets[split], 1).mean(1)


def interval(draws: np.ndarray) -> tuple[float, float]:
    return float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def verdict(diff_ci: tuple[float, float]) -> str:
    lo, hi = diff_ci
    return "holds" if lo > 0 else "does not hold (the opposite is significant)" if hi < 0 else \
        "cannot be decided at this budget"


def near_verdict(diff_ci: tuple[float, float]) -> str:
    """A claim of no difference: it holds when the whole interval lies within +-NEAR_MARGIN."""
    lo, hi = diff_ci
    if -NEAR_MARGIN < lo and hi < NEAR_MARGIN:
        return f"holds (the interval lies within +-{100 * NEAR_MARGIN:.1f})"
    if lo > 0 or hi < 0:
        return "does not hold (the difference is significant)"
    return "cannot be decided at this budget"


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def report(ledger: dict, out_md: Path, out_png: Path) -> str:
    rng = np.random.default_rng(0)
    by_variant = {v: [r for r in ledger["runs"].values() if r["variant"] == v] for v in VARIANTS}
    done = {v: rs for v, rs in by_variant.items() if rs}
    if not done:
        fail(f"error: {LEDGER}: no finished run yet")
    boot = Bootstrap(done, rng)
    counts = {len(rs) for rs in done.values()}
    lines = [f"Runs in the ledger: {sum(len(r) for r in done.values())} "
             f"({', '.join(f'{v} {len(r)}' for v, r in done.items())})."
             + ("" if len(counts) == 1 else " Variants have different numbers of seeds so far: their intervals "
                "are not alike yet."), ""]
    trained_on = ledger.get("protocol", {}).get("pack")
    moved = [f"{n} (pack {r['pack']})" for n, r in ledger["runs"].items() if r.get("pack", trained_on) != trained_on]
    if moved:
        lines[-1:-1] = [f"Trained on another pack than the ledger's ({trained_on}): {', '.join(moved)}: the data "
                        "rendered again from the same configs and seeds (the same scenes and test targets, scored on "
                        "their own render of the test splits), not bit for bit the same pack."]
    ci = {}
    for split in SPLITS:
        lines += [f"**{split}** (mean over seeds, spread min-max; [95 % bootstrap interval, seeds and targets "
                  "resampled]; the paper's ADD(-S) on Trans32K-6D):", "",
                  "| variant | seeds | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S) 0.1d | paper ADD(-S) | re median deg "
                  "| te median mm |", "|" + "---|" * 10]
        for v, rs in done.items():
            s = [r["splits"][split]["summary"] for r in rs]

            def cell(k, pct=True, s=s):
                vals = [x[k] for x in s if x[k] is not None]
                if not vals:
                    return "-"
                f = (lambda x: f"{100 * x:.1f}") if pct else (lambda x: f"{x:.2f}")
                return f"{f(np.mean(vals))} ({f(min(vals))}-{f(max(vals))})" if len(vals) > 1 else f(vals[0])

            ar_ci = interval(boot.means(v, split, "AR"))
            add_ci = interval(boot.means(v, split, "ADD(-S)"))
            ci[(v, split)] = ar_ci
            lines.append(f"| {v} | {len(rs)} | {cell('AR')} [{100 * ar_ci[0]:.1f}, {100 * ar_ci[1]:.1f}] | "
                         f"{cell('AR_VSD')} | {cell('AR_MSSD')} | {cell('AR_MSPD')} | {cell('ADD(-S) 0.1d')} "
                         f"[{100 * add_ci[0]:.1f}, {100 * add_ci[1]:.1f}] | {PAPER_ADDS[v]} | "
                         f"{cell('re_median_deg', False)} | {cell('te_median_mm', False)} |")
        lines.append("")
    lines += ["**The paper's claims** (better minus worse on the same targets, in points, with the 95 % interval "
              "of the two-level bootstrap; AR is BOP's score, ADD(-S) 0.1d the paper's):", ""]
    for better, worse, what, judge in [c + (verdict,) for c in CLAIMS] + [c + (near_verdict,) for c in NEAR_CLAIMS]:
        if better not in done or worse not in done:
            continue
        for split in SPLITS:
            parts = []
            for key, label in (("AR", "AR"), ("ADD(-S)", "ADD(-S)")):
                d = boot.means(better, split, key) - boot.means(worse, split, key)
                point = boot.mean(better, split, key) - boot.mean(worse, split, key)
                lo, hi = interval(d)
                parts.append(f"{label} {_pts(point)} [{_pts(lo)}, {_pts(hi)}]: {judge((lo, hi))}")
            lines.append(f"- {what}, {split}: " + "; ".join(parts) + ".")
    if "full" in done and "geometric" in done:
        # invariance: the refractive intermediate loses less to the held-out photos than the geometric one, i.e.
        # geometric's drop from test to test_shift minus full's is above 0
        def drop(v, key):
            return boot.means(v, "test", key) - boot.means(v, "test_shift", key)

        def point_drop(v, key):
            return boot.mean(v, "test", key) - boot.mean(v, "test_shift", key)

        parts = []
        for key in ("AR", "ADD(-S)"):
            lo, hi = interval(drop("geometric", key) - drop("full", key))
            parts.append(f"{key} lost: full {100 * point_drop('full', key):.1f}, geometric "
                         f"{100 * point_drop('geometric', key):.1f}, geometric's minus full's "
                         f"{_pts(point_drop('geometric', key) - point_drop('full', key))} [{_pts(lo)}, {_pts(hi)}]: "
                         f"{verdict((lo, hi))}")
        lines.append("- the refractive representation is less hurt by a new environment (test to test_shift): "
                     + "; ".join(parts) + ".")
    plot(done, ci, out_png)
    text = "\n".join(lines) + "\n"
    out_md.write_text(text)
    return text


def plot(done: dict, ci: dict, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    names = list(done)
    for j, split in enumerate(SPLITS):
        x = np.arange(len(names)) + (j - 0.5) * 0.3
        mean = [100 * np.mean([r["splits"][split]["summary"]["AR"] for r in done[v]]) for v in names]
        lo = [m - 100 * ci[(v, split)][0] for m, v in zip(mean, names)]
        hi = [100 * ci[(v, split)][1] - m for m, v in zip(mean, names)]
        ax.errorbar(x, mean, yerr=[lo, hi], fmt="o", capsize=4, label=split)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("AR (%)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)


# ------------------------------------------------------------------------------------------------------ main
def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", action="store_true", help="tables, plot and verdicts from the ledger alone")
    ap.add_argument("--only", default=None, help="one run, VARIANT/seedN")
    ap.add_argument("--iterations", type=int, default=None, help="override (smoke runs; not for the study)")
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    ap.add_argument("--new-pack", action="store_true",
                    help="the data differ from the ledger's pack (another render): train every run anew on them")
    args = ap.parse_args()
    if args.report:
        print(report(read_ledger(), REPO / "bench" / "results" / "ablation.md",
                     REPO / "docs" / "img" / "ablation_ar.png"))
        return
    names = [f"{v}/seed{s}" for s in map(int, args.seeds.split(",")) for v in VARIANTS]
    if args.only and args.only not in names:
        fail(f"error: --only {args.only}: not a run of the study (one of {', '.join(names)})")
    pack = prepare_data()
    pack_hash = file_hash(pack)
    ledger = read_ledger()
    # the pack is a pure function of the rendered data and its encoders (numpy's zip entries carry no time), so
    # data rendered again give the ledger's hash back; another hash means other data (or another zlib, libpng or
    # model config), and every finished run would be stale
    trained_on = ledger.get("protocol", {}).get("pack")
    if trained_on not in (None, pack_hash) and ledger["runs"] and not (args.only or args.new_pack):
        fail(f"error: {pack}: its hash {pack_hash} is not the ledger's {trained_on}: other data (or encoders) than "
             "its runs were trained on; `--new-pack` trains every run anew on them, `--only RUN` one run")
    ledger["protocol"] = {"data": "configs/datasets/ablation.yaml", "shift": "configs/datasets/ablation_shift.yaml",
                          "model": str(MODEL_CONFIG.relative_to(REPO)),
                          "pack": trained_on if trained_on and args.only and not args.new_pack else pack_hash}
    for seed in map(int, args.seeds.split(",")):
        for variant in VARIANTS:
            name = f"{variant}/seed{seed}"
            if args.only and name != args.only:
                continue
            h = run_hash(variant, seed, pack_hash, args.iterations)
            if ledger["runs"].get(name, {}).get("config_hash") == h:
                print(f"{name}: in the ledger, skipped", flush=True)
                continue
            print(f"{name}: training", flush=True)
            ledger["runs"][name] = dict(do_run(name, variant, seed, pack, h, args.iterations), pack=pack_hash)
            write_ledger(ledger)
            s = ledger["runs"][name]["splits"]
            print(f"{name}: AR test {100 * s['test']['summary']['AR']:.1f}, test_shift "
                  f"{100 * s['test_shift']['summary']['AR']:.1f} ({ledger['runs'][name]['train_s'] / 60:.0f} min)",
                  flush=True)


if __name__ == "__main__":
    main()
