"""The learner-recipe study (issue 31): which training recipe makes ReFlow6D learn rotation early at the CPU scale.

  .venv/bin/python bench/learner_recipe.py                       # every arm to 9000 iterations (hours)
  .venv/bin/python bench/learner_recipe.py --arms pm3,noaug --until 1500 --threads 1   # screening, one core
  .venv/bin/python bench/learner_recipe.py --report              # tables and plot from the ledger alone

Protocol (docs/ACCURACY.md, "The learner-recipe study"): `configs/datasets/learner_recipe.yaml` (one glass mug, 1000
training views, 200 held-out test views), every arm on the same pack of the training split, the same 9000-iteration
schedule (`configs/train/reflow6d_cpu.yaml`, batch 8, cosine from 72 %), seed 0. An arm is the CPU config with every
studied key set explicitly (ARMS), so that a later change of the stock defaults does not change what an arm means.
Each arm stops at every STAGES iteration (`reflow6d train --stop-at`, the schedule unchanged) and its checkpoint is
scored on all 200 test targets; the ledger `bench/results/learner_recipe.json` keeps one record per arm and stage
(AR and its parts, ADD(-S) 0.1d, median rotation and translation errors, the training rotation error over the last
300 iterations, the mean gradient share of each loss term over the stage, per-target AR), written as each comes
in. Rerunning skips what the ledger has (same config hash and pack) and continues an arm from its last.pt. Several
processes may run at once on disjoint arms (the ledger is updated under a lock). `control` is the code before issue
11 (commit CONTROL_COMMIT, in a git worktree) trained and scored by its own commands on the same data.
"""
from __future__ import annotations

import argparse
import csv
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation import ensure_pack, fail, file_hash, sitting_seconds, summary, target_scores  # noqa: E402 -- bench/ is not a package

REPO = Path(__file__).resolve().parent.parent
LEDGER = REPO / "bench" / "results" / "learner_recipe.json"
DATA_CONFIG = REPO / "configs" / "datasets" / "learner_recipe.yaml"
DATA = REPO / "data" / "learner_recipe"
RUNS = REPO / "runs" / "learner_recipe"
MODEL_CONFIG = REPO / "configs" / "train" / "reflow6d_cpu.yaml"
STAGES = (1500, 3000, 4500, 6000, 7500, 9000)
ROT_WINDOW = 300                  # training rotation error: mean over the last 300 iterations of a stage
# data.bg_bank 0: a fresh background per sample in every arm, as the first arms were trained (the bank came later)
SCHEDULE = {"train.iterations": 9000, "train.batch_size": 8, "train.ckpt_every": 500, "train.log_every": 10,
            "train.grad_share_every": 100, "train.seed": 0, "train.device": "cpu", "data.bg_bank": 0}
# the code before issue 11 and the settings of its 78.9-AR single-object run (docs/ACCURACY.md)
CONTROL_COMMIT = "0c59c59f8181044b7b2fad94eb745a2a97eb8eec"
CONTROL_SETS = {"train.iterations": 9000, "train.lr": 3e-4, "train.warmup_iters": 300, "train.ckpt_every": 500,
                "data.cache": True, "train.seed": 0, "train.device": "cpu"}

# today's code before this study: PyPMLoss at a third of the reference's (loss.rot 1/3 with the fixed loss gives
# the same term), GDRNPP's augmentation, raw flow into Patch-PnP, PyTorch's init, lr 8e-4 with 100 warm-up steps
BEFORE = {"loss.rot": 1 / 3, "data.color_jitter": 0.8, "data.bg_replace": 0.5, "model.pnp_flow": "raw",
          "model.pnp_init": "torch", "model.pnp_detach": False, "train.lr": 8e-4, "train.warmup_iters": 100,
          "train.pnp_gt_iters": 0, "loss.flow_unit": "px"}
FIXED = dict(BEFORE, **{"loss.rot": 1.0})          # PyPMLoss at the reference's scale
NOAUG = dict(FIXED, **{"data.color_jitter": 0.0, "data.bg_replace": 0.0})   # the authors' augmentation
NOAUG_TANH = dict(NOAUG, **{"model.pnp_flow": "tanh"})
ARMS = {
    "current": ("the code before this study (PM loss a third of PyPMLoss)", BEFORE),
    "pm3": ("PyPMLoss at the reference scale", FIXED),
    "noaug": ("pm3 + the authors' augmentation (no colour, no background change)", NOAUG),
    "noaug_tanh": ("noaug + bounded flow into Patch-PnP", NOAUG_TANH),
    "noaug_tanh_lr3e-4": ("noaug_tanh at lr 3e-4, 300 warm-up iterations", dict(NOAUG_TANH, **{
        "train.lr": 3e-4, "train.warmup_iters": 300})),
    "noaug_tanh_gdrninit": ("noaug_tanh with GDRN's Patch-PnP init", dict(NOAUG_TANH, **{"model.pnp_init": "gdrn"})),
    "noaug_tanh_gtwarm": ("noaug_tanh, Patch-PnP on GT maps for 1000 iterations",
                          dict(NOAUG_TANH, **{"train.pnp_gt_iters": 1000})),
    "noaug_tanh_rot3": ("noaug_tanh with rotation weight 3", dict(NOAUG_TANH, **{"loss.rot": 3.0})),
    "bg_tanh": ("pm3 + background change 0.5 without colour, bounded flow", dict(FIXED, **{
        "data.color_jitter": 0.0, "model.pnp_flow": "tanh"})),
    "noaug_tanh_flowmap": ("noaug_tanh with the flow term in fractions of the map (as before issue 11)",
                           dict(NOAUG_TANH, **{"loss.flow_unit": "map"})),
    "flowmap": ("pm3 (GDRNPP's augmentation) with the flow term in fractions of the map",
                dict(FIXED, **{"loss.flow_unit": "map"})),
    "control": ("the code before issue 11 (its lr 3e-4 single-object recipe)", CONTROL_SETS),
    # no studied key set: what `reflow6d train --config reflow6d_cpu` does today. When it resolves to another arm's
    # config, that arm's records are its own (twin_record), so the stock defaults are checked, not retrained
    "stock": ("the stock config as shipped (only the schedule set)", {}),
}


def py(*args, env=None, cwd=REPO) -> None:
    r = subprocess.run([sys.executable, *map(str, args)], cwd=cwd, env=env)
    if r.returncode != 0:
        fail(f"error: {' '.join(map(str, args[:3]))} ... failed (exit {r.returncode})")


def sets_of(arm: str) -> list[str]:
    settings = ARMS[arm][1] if arm == "control" else {**SCHEDULE, **ARMS[arm][1]}
    return [f"{k}={json.dumps(v)}" for k, v in settings.items()]


def prepare_data() -> Path:
    py("-m", "matting_render.cli", "render", "--config", DATA_CONFIG, "--out", DATA, "--resume")
    return ensure_pack(DATA, RUNS / "train.npz", MODEL_CONFIG)


def arm_hash(arm: str, pack_hash: str) -> str:
    """What makes an arm: its resolved training config (every key of the base chain), the pack and the data."""
    cfg = {"commit": CONTROL_COMMIT, "sets": sets_of(arm)} if arm == "control" else resolved(arm)
    text = json.dumps({"config": cfg, "pack": pack_hash, "data": DATA_CONFIG.read_text()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------------ ledger
def read_ledger() -> dict:
    return json.loads(LEDGER.read_text()) if LEDGER.is_file() else {"records": []}


def add_record(rec: dict) -> None:
    """Under a lock, re-read and write the ledger with `rec` replacing the arm's record at that stage."""
    from filelock import FileLock

    with FileLock(str(LEDGER) + ".lock"):
        ledger = read_ledger()
        ledger["records"] = [r for r in ledger["records"]
                             if (r["arm"], r["iterations"]) != (rec["arm"], rec["iterations"])] + [rec]
        ledger["records"].sort(key=lambda r: (r["arm"], r["iterations"]))
        ledger["protocol"] = {"data": str(DATA_CONFIG.relative_to(REPO)), "model": str(MODEL_CONFIG.relative_to(REPO)),
                              "stages": list(STAGES), "schedule": SCHEDULE, "control_commit": CONTROL_COMMIT}
        tmp = LEDGER.with_suffix(".tmp")
        tmp.write_text(json.dumps(ledger, indent=1) + "\n")
        os.replace(tmp, LEDGER)


def resolved(arm: str) -> dict:
    """The arm's training config as `reflow6d train` resolves it (every key of the base chain)."""
    from reflow6d.config import load_config

    return load_config(MODEL_CONFIG, sets_of(arm)).to_dict()


def folder_config(arm: str) -> dict | None:
    """The resolved config in the arm's run folder (config.yaml, written by `reflow6d train`), None before one."""
    f = RUNS / arm / "config.yaml"
    if not f.is_file():
        return None
    import yaml

    return yaml.safe_load(f.read_text())


def record_config(r: dict) -> dict | None:
    """The resolved config a record was trained with: its own, or (records written before they kept it) its
    run folder's."""
    return r["config"] if "config" in r else folder_config(r["arm"])


def have(arm: str, stage: int, pack_hash: str) -> bool:
    """The ledger holds this arm's stage, trained on this pack with the arm's config: every key both configs have
    is equal (a key added to the code since, at a value that keeps the old behaviour, does not count)."""
    from reflow6d.train import config_changes

    for r in read_ledger()["records"]:
        if r["arm"] != arm or r["iterations"] != stage or r["pack"] != pack_hash:
            continue
        if arm == "control":
            return r["config_hash"] == arm_hash(arm, pack_hash)
        trained = record_config(r)
        if trained is not None and config_changes(trained, resolved(arm)) is None:
            return True
    return False


def log_stats(log_csv: Path, stage: int) -> dict:
    """From log.csv: the training rotation error over the last ROT_WINDOW iterations up to `stage`, the mean
    gradient share of each term over (stage - 1500, stage], the run's training seconds (summed over sittings)."""
    with open(log_csv) as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= stage]
    rot = [float(r["rot_err_deg"]) for r in rows if int(r["iteration"]) > stage - ROT_WINDOW]
    prev = max([s for s in STAGES if s < stage], default=0)
    shares = {}
    for k in rows[0] if rows else []:
        if k.startswith("gshare_"):
            vals = [float(r[k]) for r in rows if r.get(k) and int(r["iteration"]) > prev]
            if vals:
                shares[k[len("gshare_"):]] = float(np.mean(vals))
    return {"train_rot_err_deg": float(np.mean(rot)) if rot else None, "grad_shares": shares,
            "train_s": sitting_seconds(rows)}


def record(arm: str, stage: int, h: str, pack_hash: str, metrics: dict, stats: dict, threads: int) -> dict:
    s = summary(metrics)
    return {"arm": arm, "iterations": stage, "targets": s["targets"], "AR": s["AR"], "AR_VSD": s["AR_VSD"],
            "AR_MSSD": s["AR_MSSD"], "AR_MSPD": s["AR_MSPD"], "ADD(-S) 0.1d": s["ADD(-S) 0.1d"],
            "re_median_deg": s["re_median_deg"], "te_median_mm": s["te_median_mm"], **stats,
            "config_hash": h, "pack": pack_hash, "threads": threads,
            "config": None if arm == "control" else resolved(arm),
            # per-target AR needs each target's VSD errors: the control's older metrics.json has none
            "target_AR": ([round(t["AR"], 4) for t in target_scores(metrics)]
                          if all("vsd" in p for p in metrics.get("instances", [{}])) else None),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}}


# ------------------------------------------------------------------------------------------------------ arms
def run_folder(arm: str, h: str) -> Path:
    """The arm's run folder, emptied first when it holds a run of another config (its config.yaml differs in a
    key both have; control: its hash marker differs), so that an arm is only ever continued, never mixed."""
    from reflow6d.train import config_changes

    out = RUNS / arm
    marker = out / "run_hash"
    if arm == "control":
        stale = marker.is_file() and marker.read_text().strip() != h
    else:
        trained = folder_config(arm)
        stale = trained is not None and config_changes(trained, resolved(arm)) is not None
    if out.exists() and stale:
        print(f"{arm}: {out} was trained with another config; starting it anew", flush=True)
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(h + "\n")
    return out


STUDIED = sorted({k for arm, (_, sets) in ARMS.items() if arm != "control" for k in sets})   # "section.key"


def twin_record(arm: str, stage: int, pack_hash: str) -> dict | None:
    """Another arm's record at `stage` trained with this arm's resolved config, as this arm's, or None: every
    studied key present in the record and equal (a record older than a key trained at that key's old default,
    so a missing one is a difference), every other key both have equal."""
    from reflow6d.train import config_changes

    mine, missing = resolved(arm), object()
    sections_keys = [k.split(".", 1) for k in STUDIED]
    for r in read_ledger()["records"]:
        theirs = record_config(r) if r["arm"] not in (arm, "control") else None
        if theirs is None or r["iterations"] != stage or r["pack"] != pack_hash:
            continue
        if (all(theirs.get(sec, {}).get(key, missing) == mine[sec][key] for sec, key in sections_keys)
                and config_changes(theirs, mine) is None):
            return dict(r, arm=arm, twin_of=r["arm"])
    return None


def run_arm(arm: str, pack: Path, pack_hash: str, until: int, threads: int) -> None:
    h = arm_hash(arm, pack_hash)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    todo = [s for s in STAGES if s <= until and not have(arm, s, pack_hash)]
    for stage in list(todo):
        twin = twin_record(arm, stage, pack_hash)
        if twin is not None:
            add_record(twin)
            todo.remove(stage)
            print(f"{arm} @ {stage}: the same training config as {twin['twin_of']}: its record "
                  f"(AR {100 * twin['AR']:.1f})", flush=True)
    if not todo:
        print(f"{arm}: in the ledger up to {until}, skipped", flush=True)
        return
    out = run_folder(arm, h)
    if arm == "control":
        return run_control(out, h, pack_hash, todo, env, threads)
    for stage in todo:
        print(f"{arm}: training to {stage}", flush=True)
        args = ["-m", "reflow6d.cli", "train", "--data", pack, "--config", MODEL_CONFIG, "--out", out,
                "--stop-at", stage] + [a for s in sets_of(arm) for a in ("--set", s)]
        if (out / "last.pt").is_file():
            args.append("--resume")
        py(*args, env=env)
        ev = out / f"eval_{stage}"
        py("-m", "reflow6d.cli", "evaluate", "--data", DATA, "--split", "test", "--checkpoint", out / "last.pt",
           "--out", ev, "--device", "cpu", "--runtime", "torch", "--overlays", 4, env=env)
        rec = record(arm, stage, h, pack_hash, json.loads((ev / "metrics.json").read_text()),
                     log_stats(out / "log.csv", stage), threads)
        add_record(rec)
        print(f"{arm} @ {stage}: AR {100 * rec['AR']:.1f}, ADD(-S) {100 * rec['ADD(-S) 0.1d']:.1f}, re median "
              f"{rec['re_median_deg']:.1f} deg, training rotation error {rec['train_rot_err_deg']:.1f} deg", flush=True)


def control_tree() -> Path:
    tree = RUNS / "control_code"
    if not (tree / "reflow6d").is_dir():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(tree), CONTROL_COMMIT],
                       check=True, capture_output=True)
    return tree


def run_control(out: Path, h: str, pack_hash: str, stages: list[int], env: dict, threads: int) -> None:
    """The old code has no --stop-at: one training to 9000 (resumed from last.pt when there is one) whose checkpoint
    is copied at each stage and scored by the old `evaluate` as soon as it appears, while training goes on (BOP
    folder, no pack: the old loader reads the dataset itself)."""
    tree = control_tree()
    env = dict(env, PYTHONPATH=str(tree))
    snaps = out / "snaps"
    snaps.mkdir(exist_ok=True)
    args = ["-m", "reflow6d.cli", "train", "--data", DATA, "--config", tree / "configs" / "reflow6d_cpu.yaml",
            "--out", out] + [a for s in sets_of("control") for a in ("--set", s)]
    if (out / "last.pt").is_file():
        args.append("--resume")
    proc = subprocess.Popen([sys.executable, *map(str, args)], cwd=tree, env=env)
    todo, seen = list(stages), {}
    while todo:
        running = proc.poll() is None
        _snapshot(out, snaps, seen)
        for stage in [s for s in todo if (snaps / f"it{s}.pt").is_file()]:
            _score_control(out, snaps / f"it{stage}.pt", stage, h, pack_hash, env, tree, threads)
            todo.remove(stage)
        if not running:
            break
        time.sleep(20)
    if proc.wait() != 0:
        fail(f"error: control training failed (exit {proc.returncode})")


def _score_control(out: Path, snap: Path, stage: int, h: str, pack_hash: str, env: dict, tree: Path,
                   threads: int) -> None:
    ev = out / f"eval_{stage}"
    py("-m", "reflow6d.cli", "evaluate", "--data", DATA, "--split", "test", "--checkpoint", snap, "--out", ev,
       "--device", "cpu", env=env, cwd=tree)
    rec = record("control", stage, h, pack_hash, json.loads((ev / "metrics.json").read_text()),
                 log_stats(out / "log.csv", stage), threads)
    add_record(rec)
    print(f"control @ {stage}: AR {100 * rec['AR']:.1f}, re median {rec['re_median_deg']:.1f} deg, training "
          f"rotation error {rec['train_rot_err_deg']:.1f} deg", flush=True)


def _snapshot(out: Path, snaps: Path, seen: dict) -> None:
    """Copy last.pt to snaps/itN.pt when it holds a stage's iteration N (read from the file's own record, memory-
    mapped, only when the file changed since `seen` records it: last.pt -> the mtime it was read at)."""
    last = out / "last.pt"
    if not last.is_file() or seen.get(last) == last.stat().st_mtime:
        return
    import torch

    mtime = last.stat().st_mtime
    try:
        it = int(torch.load(last, map_location="cpu", weights_only=False, mmap=True)["iteration"])
    except Exception:  # noqa: BLE001 -- being replaced right now: the next poll reads it
        return
    seen[last] = mtime
    if it in STAGES and not (snaps / f"it{it}.pt").is_file():
        shutil.copyfile(last, snaps / f"it{it}.pt.tmp")
        os.replace(snaps / f"it{it}.pt.tmp", snaps / f"it{it}.pt")


# ------------------------------------------------------------------------------------------------------ report
def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _num(x, fmt="{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def report(ledger: dict, out_md: Path, out_png: Path) -> str:
    recs = ledger["records"]
    arms = [a for a in ARMS if any(r["arm"] == a for r in recs)]
    lines = ["| arm | iterations | targets | AR | ADD(-S) 0.1d | re median deg | te median mm | training re deg "
             "(last 300 it) | train min |", "|---|---|---|---|---|---|---|---|---|"]
    for a in arms:
        for r in sorted((r for r in recs if r["arm"] == a), key=lambda r: r["iterations"]):
            lines.append(f"| {a} | {r['iterations']} | {r['targets']} | {_pct(r['AR'])} | {_pct(r['ADD(-S) 0.1d'])} | "
                         f"{_num(r['re_median_deg'])} | {_num(r['te_median_mm'])} | "
                         f"{_num(r['train_rot_err_deg'])} | {_num(r['train_s'] / 60, '{:.0f}')} |")
    terms = sorted({k for r in recs for k in r.get("grad_shares", {})})
    lines += ["", "Gradient shares on the backbone, mean over iterations 1-1500 (percent):", "",
              "| arm | " + " | ".join(terms) + " |", "|---|" + "---|" * len(terms)]
    for a in arms:
        first = [r for r in recs if r["arm"] == a and r["iterations"] == STAGES[0] and r.get("grad_shares")]
        if first:
            g = first[0]["grad_shares"]
            lines.append(f"| {a} | " + " | ".join(_pct(g.get(t)) for t in terms) + " |")
    lines += ["", "Arms:", ""] + [f"- `{a}`: {ARMS[a][0]}" for a in arms]
    text = "\n".join(lines) + "\n"
    out_md.write_text(text)
    plot(recs, arms, out_png)
    return text


def plot(recs: list, arms: list, out_png: Path) -> None:
    from reflow6d.plots import Series, line_plot

    series = []
    for a in arms:
        rs = sorted((r for r in recs if r["arm"] == a), key=lambda r: r["iterations"])
        series.append(Series(a, [r["iterations"] for r in rs], [100 * r["AR"] for r in rs], markers=True,
                             width=2.0 if a in ("stock", "control") else 1.0, dashed=a == "stock"))
    line_plot(out_png, series, ylabel="AR on 200 held-out views", title="learner recipe: AR against iteration")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", action="store_true", help="tables and plot from the ledger alone")
    ap.add_argument("--arms", default=",".join(a for a in ARMS if a != "control"),
                    help="comma-separated arms (default: all but control)")
    ap.add_argument("--until", type=int, default=STAGES[-1], help="train and score the stages up to this iteration")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads per training (OMP_NUM_THREADS)")
    args = ap.parse_args()
    if args.report:
        print(report(read_ledger(), REPO / "bench" / "results" / "learner_recipe.md",
                     REPO / "docs" / "img" / "learner_recipe_ar.png"))
        return
    arms = args.arms.split(",")
    unknown = [a for a in arms if a not in ARMS]
    if unknown:
        fail(f"error: --arms {unknown[0]}: not an arm of the study (one of {', '.join(ARMS)})")
    if args.until not in STAGES:
        fail(f"error: --until {args.until}: not a stage (one of {', '.join(map(str, STAGES))})")
    pack = prepare_data()
    pack_hash = file_hash(pack)
    for arm in arms:
        run_arm(arm, pack, pack_hash, args.until, args.threads)


if __name__ == "__main__":
    main()
