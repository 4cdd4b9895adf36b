"""Training (the `reflow6d train` command, reflow6d.commands): Ranger, warm-up / flat / cosine schedule, checkpoints
+ resume, CSV + PNG log, from a BOP folder or a pack (reflow6d.pack).

The typed config is reflow6d.config. CPU by default, CUDA when present (`train.amp: bf16` autocasts the forward
pass, `train.channels_last` runs NHWC convolutions); under `torchrun --nproc_per_node N -m reflow6d.cli train ...`
(or `-m reflow6d.learner train`) it runs DistributedDataParallel: one process per GPU, NCCL (gloo on CPU), each
process a 1/N share of every epoch at batch train.batch_size. No click, YAML or matplotlib needed here (the
learner machine): the run's config.yaml is written as JSON (a YAML subset) without PyYAML, curves.png is skipped
without matplotlib.
"""
from __future__ import annotations

import csv
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path

from matting_render import io
from matting_render.errors import InputError

from .checkpoint import save_checkpoint
from .config import Config, apply_ablations, load_config  # noqa: F401 -- apply_ablations, load_config: re-exported
from .distributed import DebugDump, gather, mean_over_ranks, world
from .stream import DataStream, make_loader


def lr_factor(it: int, total: int, warmup_iters: int, warmup_factor: float, anneal_point: float) -> float:
    """Linear warm-up from warmup_factor, flat, then cosine from anneal_point * total down to 0 at total."""
    f = 1.0
    if it < warmup_iters:
        a = it / warmup_iters
        f = warmup_factor * (1 - a) + a
    start = anneal_point * total
    if it >= start and total > start:
        f *= 0.5 * (1 + math.cos(math.pi * min(1.0, (it - start) / (total - start))))
    return f


# ------------------------------------------------------------------------------------------------ setup
def _setup_distributed(device_opt: str):
    import torch
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:   # torchrun: RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR / PORT in the environment
        local = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = torch.cuda.is_available() and device_opt != "cpu"
        dev = torch.device(f"cuda:{local}" if use_cuda else "cpu")
        if use_cuda:   # before the process group: NCCL binds each rank to the current device
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if use_cuda else "gloo")
        return dev, dist.get_rank(), world
    if device_opt == "auto":
        device_opt = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device_opt), 0, 1


def _seed_everything(seed: int) -> None:
    import numpy as np
    import torch

    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


@dataclass
class _Run:
    """What the training loop works on."""
    cfg: Config
    device: object
    rank: int
    obj_ids: list
    stream: DataStream
    model: object              # the bare module (checkpoints)
    net: object                # the module stepped: model, or its DistributedDataParallel wrapper
    optim: object
    sched: object
    ctx: object                # losses.PoseLossContext
    ckpt_path: Path
    objects: dict | None = None   # names and models_info fingerprint stored in checkpoints (save_checkpoint)
    ema: object = None            # torch.optim.swa_utils.AveragedModel of `model` (train.ema), or None
    watch: object = None          # reflow6d.watch.Watch on rank 0: validation, best.pt, TensorBoard
    threads_before: int | None = None   # torch intra-op threads of the run resumed from (its last.pt)


def _dataset(data_root, obj_specs, cfg: Config, pack=None):
    """(dataset, obj_ids): a BOP folder's, or a pack's (reflow6d.pack, already read) when `pack` is given."""
    from .data import check_color_ops
    from .model import input_normalisation

    check_color_ops(cfg.data)
    norm = input_normalisation(cfg.model)
    if pack is not None:
        from .pack import PackedDataset

        pack.check_config(cfg)
        obj_ids = pack.resolve_obj_ids(obj_specs)
        return PackedDataset(pack, obj_ids, cfg.data, norm), obj_ids
    from matting_render.bop import resolve_obj_ids

    from .data import BOPMatteDataset

    obj_ids = resolve_obj_ids(data_root, obj_specs)
    return BOPMatteDataset(data_root, obj_ids, cfg.data, n_regions=cfg.model.n_regions, normalisation=norm), obj_ids


def _build(data_root, obj_specs, cfg: Config, device, rank: int, world: int, ckpt_path: Path, pack=None) -> _Run:
    import torch

    from .losses import PoseLossContext
    from .model import ReFlow6D
    from .ranger import Ranger

    tc = cfg.train
    ds, obj_ids = _dataset(data_root, obj_specs, cfg, pack)
    loader, sampler = make_loader(ds, tc, world, data_root, device)
    layout = torch.channels_last if tc.channels_last else torch.contiguous_format
    model = ReFlow6D(cfg.model, cfg.data.input_res, len(obj_ids), [ds.models[o].xyz_min for o in obj_ids],
                     [ds.models[o].xyz_size for o in obj_ids]).to(device, memory_format=layout)
    ctx = PoseLossContext([ds.models[o] for o in obj_ids], cfg.loss.max_sym_disc_step, device)
    optim = Ranger(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        optim, lambda it: lr_factor(it, tc.iterations, tc.warmup_iters, tc.warmup_factor, tc.anneal_point))
    return _Run(cfg, device, rank, obj_ids, DataStream(loader, sampler), model, model, optim, sched, ctx, ckpt_path)


def _wrap_distributed(run: _Run, world: int) -> None:
    if world > 1:
        import torch

        ids = [run.device.index] if run.device.type == "cuda" else None
        run.net = torch.nn.parallel.DistributedDataParallel(run.model, device_ids=ids)


def _write_run_config(out_dir: Path, cfg: Config) -> None:
    """config.yaml of the run: YAML, or JSON (which YAML parsers read as it is) where PyYAML is missing."""
    try:
        import yaml
    except ImportError:
        import json

        text = json.dumps(cfg.to_dict(), indent=1) + "\n"
    else:
        text = yaml.safe_dump(cfg.to_dict(), sort_keys=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    with io.atomic_target(out_dir / "config.yaml") as tmp:
        tmp.write_text(text)


# keys a resumed run may change: how long, where and how fast it runs, and how the network was first initialised
RESUME_MAY_CHANGE = {("train", "iterations"), ("train", "device"), ("train", "log_every"), ("train", "ckpt_every"),
                     ("train", "amp"), ("train", "channels_last"), ("data", "num_workers"), ("data", "cache"),
                     ("model", "backbone_ckpt"), ("model", "pretrained"), ("train", "grad_share_every"),
                     ("train", "val_every"), ("train", "val_data"), ("train", "val_targets"), ("train", "tensorboard")}


def config_changes(trained: dict, now: dict) -> tuple[str, str] | None:
    """The first key (section.key=value, as trained and as now) that differs between a checkpoint's config and
    this run's, outside RESUME_MAY_CHANGE; keys one of them lacks (added to the config since) are not compared."""
    for section, keys in now.items():
        for key, value in keys.items():
            if (section, key) in RESUME_MAY_CHANGE or key not in trained.get(section, {}):
                continue
            old = trained[section][key]
            same_list = isinstance(old, (list, tuple)) and isinstance(value, (list, tuple)) and list(old) == list(value)
            if old != value and not same_list:
                return f"{section}.{key}={old!r}", f"{section}.{key}={value!r}"
    return None


def _resume(run: _Run, csv_path: Path) -> int:
    """Model, optimiser and schedule from run.ckpt_path; log rows after it dropped. Returns its iteration."""

    from .checkpoint import read_checkpoint

    st = read_checkpoint(run.ckpt_path, run.device, " to resume")
    if st.get("weights_only"):
        raise InputError(run.ckpt_path, "is an exported weights-only checkpoint (reflow6d export: no optimiser, "
                                        "schedule or data stream): resume from the run's own last.pt")
    if list(st.get("obj_ids", [])) != list(run.obj_ids):
        raise InputError(run.ckpt_path, f"was trained on objects {st.get('obj_ids')}, this run has {run.obj_ids}: "
                                        "use another --out (or train without --resume)")
    if run.objects and st.get("models_info_sha256") not in (None, run.objects.get("models_info_sha256")):
        raise InputError(run.ckpt_path, "was trained on other models (models_info.json differs): use another --out")
    try:
        run.model.load_state_dict(st["state_dict"])
    except RuntimeError:
        raise InputError(run.ckpt_path, "its network differs from this config's (head, input size, objects): "
                                        "resume with the run's config.yaml, or use another --out") from None
    from .config import with_keys_before

    changed = config_changes(with_keys_before(st.get("config", {})), run.cfg.to_dict())
    if changed:
        raise InputError(run.ckpt_path, f"was trained with {changed[0]}, this config has {changed[1]}: resume "
                                        "with the run's config.yaml, or use another --out")
    if "optimizer" in st:
        run.optim.load_state_dict(st["optimizer"])
        run.sched.load_state_dict(st["scheduler"])
    streams = st.get("data_stream_ranks") or []     # torchrun: one per rank, if the number of ranks is the same
    if len(streams) == world() and run.rank < len(streams):
        run.stream.restore(streams[run.rank])
    elif "data_stream" in st:    # checkpoints before it: the data restart from the first batch
        run.stream.restore(st["data_stream"])
    if run.ema is not None and "ema_state_dict" in st:
        run.ema.load_state_dict(st["ema_state_dict"])
    start = int(st["iteration"])
    run.threads_before = st.get("torch_threads")
    if run.rank == 0 and csv_path.is_file():  # drop rows logged after the checkpoint (a killed run's tail)
        _truncate_log(csv_path, start)
    return start


# ------------------------------------------------------------------------------------------------ logging
def _truncate_log(csv_path, last_iteration: int) -> None:
    with open(csv_path) as f:
        lines = f.readlines()
    keep = lines[:1] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= last_iteration]
    with io.atomic_target(csv_path) as tmp:
        tmp.write_text("".join(keep))


class CsvLog:
    """log.csv, opened on the first row: appended to when `append` and it exists (resume), else a new file."""

    def __init__(self, path, append: bool):
        self.path, self.append = Path(path), append
        self._fh = self._writer = None

    def write(self, row: dict) -> None:
        if self._writer is None:
            new = not self.append or not self.path.is_file()
            fields = list(row)
            if not new:   # a resumed run's first row may lack columns (gradient shares): the file's header rules
                with open(self.path, newline="") as f:
                    fields = next(csv.reader(f), None) or fields
            self._fh = open(self.path, "w" if new else "a", newline="")  # closed by close()
            self._writer = csv.DictWriter(self._fh, fieldnames=fields, extrasaction="ignore", restval="")
            if new:
                self._writer.writeheader()
        self._writer.writerow(row)
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
        self._fh = self._writer = None

    def __enter__(self) -> CsvLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _log_row(run: _Run, done: int, out: dict, batch: dict, terms: dict, t0: float) -> tuple[dict, dict]:
    """(the row to log, this process's own values): under torchrun every rank calls it at the same iterations,
    and the loss terms and rot_err_deg are the mean over the ranks (each rank's batch is the same size)."""
    from .data import T_UNIT
    from .losses import predicted_pose, rotation_errors_deg

    R_pred = predicted_pose({k: v.detach() for k, v in out.items()}, batch, T_UNIT)[0]
    mine = {k: float(v.detach()) for k, v in terms.items()}
    mine["rot_err_deg"] = float(rotation_errors_deg(R_pred, batch["R"], batch["obj_index"], run.ctx).mean())
    row = {"iteration": done, "lr": run.sched.get_last_lr()[0], "time_s": round(time.time() - t0, 3)}
    return row | mean_over_ranks(mine, run.device), mine


# ------------------------------------------------------------------------------------------------ training
def gradient_shares(terms: dict, params) -> dict[str, float]:
    """Each loss term's share of the gradient on `params` (the backbone's): |g_term| / sum of every term's |g|,
    as `gshare_<term>` (one backward pass per term; the graph is kept for the step's own)."""
    import torch

    norms = {}
    for name, value in terms.items():
        if name == "total" or not value.requires_grad:
            continue
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        squares = [(g.float() ** 2).sum() for g in grads if g is not None]   # none: the term misses the backbone
        norms[name] = float(torch.sqrt(sum(squares, torch.zeros(()))))
    total = sum(norms.values()) or 1.0
    return {f"gshare_{k}": v / total for k, v in norms.items()}


def _step(run: _Run, batch: dict, iteration: int = 0) -> tuple[dict, dict, dict]:
    """One optimiser step on `batch` (already on the device) at 0-based `iteration`: (network outputs, loss
    terms, gradient shares: filled every train.grad_share_every iterations on a run of one process; under
    torchrun none, as before: they are a one-process diagnostic, measured on the bare module)."""
    import torch

    from .data import T_UNIT
    from .losses import compute_losses
    from .model import gt_pnp_maps

    tc = run.cfg.train
    img = batch["img"].contiguous(memory_format=torch.channels_last) if tc.channels_last else batch["img"]
    gt_maps = gt_pnp_maps(batch, run.cfg.model.n_regions) if iteration < tc.pnp_gt_iters else None
    with torch.autocast(run.device.type, torch.bfloat16, enabled=tc.amp == "bf16"):
        out = run.net(img, batch["coord"], batch["obj_index"], gt_maps)
    out = {k: v.float() for k, v in out.items()}     # the losses in float32 (bf16: no gradient scaling needed)
    terms = compute_losses(out, batch, run.cfg.loss, run.ctx, T_UNIT)
    done = iteration + 1
    shares = {}
    if tc.grad_share_every and run.net is run.model and (done == 1 or done % tc.grad_share_every == 0):
        shares = gradient_shares(terms, [p for p in run.model.backbone.parameters() if p.requires_grad])
    run.optim.zero_grad(set_to_none=True)
    terms["total"].backward()
    run.optim.step()
    run.sched.step()
    if run.ema is not None:
        run.ema.update_parameters(run.model)
    return out, terms, shares


def _loop(run: _Run, start: int, end: int, log: CsvLog, progress: bool) -> dict:
    """Iterations start .. end (train.iterations, or an earlier stop) of the train.iterations schedule: log every
    log_every (rank 0), checkpoint every ckpt_every. Returns the last row logged ({} if none)."""
    from matting_render.progress import bar as progress_bar

    tc, last, t0 = run.cfg.train, {}, time.time()
    total = end
    dump = DebugDump.from_env(run.rank, run.model)
    run.net.train()
    with progress_bar(total=total, initial=start, desc="train", enabled=progress and run.rank == 0,
                      dynamic_ncols=True) as bar:
        for it, batch in zip(range(start, total), run.stream):
            batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}
            out, terms, shares = _step(run, batch, it)
            bar.update(1)
            done = it + 1
            # the schedule's first and last steps are logged too (each term's starting magnitude shows the balance
            # of the losses); a stop or a resume adds no row, so a resumed run's log.csv is the uninterrupted one's.
            # Every rank reaches here at the same iterations (no shares under DDP): the row is a mean over ranks
            mine = None
            if shares or done % tc.log_every == 0 or done in (1, tc.iterations):
                row, mine = _log_row(run, done, out, batch, terms, t0)
                if run.rank == 0:
                    last = row | shares
                    log.write(last)
                    if run.watch is not None:
                        run.watch.logged(last, done)
                    bar.set_postfix(loss=f"{last['total']:.3f}", rot=f"{last['rot_err_deg']:.1f}")
            if dump is not None:
                dump.step(done, batch, mine)
            if run.watch is not None and run.watch.due(done, total):
                val = run.watch.validate(run.model, run.obj_ids, done, out, batch)
                bar.set_postfix(loss=f"{last.get('total', 0):.3f}", val_AR=f"{100 * (val['AR'] or 0):.1f}")
            if done % tc.ckpt_every == 0 and done < total:
                _save(run, done)
    if dump is not None:
        dump.close()
    return last


def _save(run: _Run, iteration: int) -> None:
    """last.pt, written by rank 0; under torchrun every rank calls it (the ranks' data streams are gathered)."""
    import torch

    ranks = gather(run.stream.state())    # torchrun: each rank resumes its own shuffle and augmentation
    if run.rank == 0:
        extra = {"torch_threads": torch.get_num_threads()} | ({"data_stream_ranks": ranks} if ranks else {})
        save_checkpoint(run.ckpt_path, run.model, run.cfg, run.obj_ids, iteration, run.optim, run.sched,
                        run.objects, run.stream, run.ema, extra=extra)


def loss_balance(csv_path) -> dict[str, tuple[float, float]]:
    """Each loss term's magnitude at the first and the last logged iteration of log.csv: {term: (first, last)}."""
    if not Path(csv_path).is_file():
        return {}
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    skip = {"iteration", "lr", "time_s", "total", "rot_err_deg"}
    return {k: (float(rows[0][k]), float(rows[-1][k])) for k in rows[0]
            if k not in skip and not k.startswith("gshare_")
            and rows[0][k] not in ("", None) and rows[-1][k] not in ("", None)}


def _have_module(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except ValueError:   # in sys.modules as None: made unimportable
        return False


def train(data_root, obj_specs, cfg: Config, out_dir, resume: bool = False, progress: bool = True,
          stop_at: int | None = None) -> dict:
    """Train on DATASET/<cfg.data.split>, or on a pack file's training windows (data_root a file: reflow6d.pack);
    writes out_dir/{last.pt, log.csv, curves.png, config.yaml}. `stop_at`: stop after that iteration of the
    train.iterations schedule (a later `resume` continues it, as if never stopped). Returns {"iteration",
    "checkpoint", "last": last logged row}."""
    from .checkpoint import checkpoint_objects
    from .pack import is_pack, read_pack

    out_dir = Path(out_dir)
    pack = None
    if is_pack(data_root):
        pack = read_pack(data_root)
    device, rank, world = _setup_distributed(cfg.train.device)
    if rank == 0:   # a checkpoint save killed midway (SIGKILL) left its .last.*.pt temporary
        io.remove_stale_temporaries(out_dir)
    _seed_everything(cfg.train.seed + rank)
    run = _build(data_root, obj_specs, cfg, device, rank, world, out_dir / "last.pt", pack)
    run.objects = pack.objects_record(run.obj_ids) if pack is not None else checkpoint_objects(data_root, run.obj_ids)
    csv_path = out_dir / "log.csv"
    from .watch import make_ema

    run.ema = make_ema(run.model, cfg.train.ema)
    start = _resume(run, csv_path) if resume and run.ckpt_path.is_file() else 0
    _wrap_distributed(run, world)
    if rank == 0:
        _write_run_config(out_dir, cfg)
        run.watch = _watch(run, out_dir, start, pack, data_root)
    end = cfg.train.iterations if stop_at is None else min(stop_at, cfg.train.iterations)
    try:
        with CsvLog(csv_path, append=resume) as log:
            last = _loop(run, start, end, log, progress)
    finally:
        if run.watch is not None:
            run.watch.close()
    final = max(start, end)
    _save(run, final)
    if rank == 0:
        if csv_path.is_file() and _have_module("matplotlib"):   # the learner machine has none: log.csv holds it
            from .plots import plot_training_log

            plot_training_log(csv_path, out_dir / "curves.png")
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    import torch

    return {"iteration": final, "checkpoint": str(run.ckpt_path), "last": last,
            "threads": (run.threads_before, torch.get_num_threads()) if start else None}


def _watch(run: _Run, out_dir: Path, start: int, pack, data_root):
    """The run's Watch (validation when train.val_every, the EMA, TensorBoard)."""
    from .watch import Validator, Watch, validation_pack

    val_pack = validation_pack(run.cfg, pack, data_root)
    validator = Validator(val_pack, run.cfg.train.val_targets, run.device) if val_pack is not None else None

    def save_best(weights, iteration, row):
        save_checkpoint(out_dir / "best.pt", weights, run.cfg, run.obj_ids, iteration, objects=run.objects,
                        extra={"validation": row})

    return Watch(out_dir, run.cfg, start, validator, run.ema, save_best)


def plan_runs(data_root, obj_specs, out_dir, per_object: bool = False) -> list[tuple[list, Path]]:
    """[(object specs, run folder)] of a `train` command: one class-aware run, or one run per object into
    OUT/<object name>/ (a dataset folder's or a pack's objects)."""
    if not per_object:
        return [(list(obj_specs), Path(out_dir))]
    from .pack import is_pack, read_pack

    if is_pack(data_root):
        pack = read_pack(data_root)
        names, obj_ids = pack.names, pack.resolve_obj_ids(obj_specs)
    else:
        from matting_render.bop import object_names, resolve_obj_ids

        names, obj_ids = object_names(data_root), resolve_obj_ids(data_root, obj_specs)
    return [([str(o)], Path(out_dir) / names.get(o, f"obj_{o:06d}")) for o in obj_ids]


def run_summary(res: dict, run_dir: Path) -> list[str]:
    """What a `train` command prints after a run: the loss balance and the files written."""
    balance = loss_balance(run_dir / "log.csv")
    files = [p for p in (run_dir / "log.csv", run_dir / "curves.png") if p.is_file()]
    lines = ["loss terms, first -> last logged iteration: "
             + ", ".join(f"{k} {a:.4g} -> {b:.4g}" for k, (a, b) in balance.items())] if balance else [
        "no iteration trained (--iterations 0): last.pt holds the initial weights, no log.csv"]
    before, now = res.get("threads") or (None, None)
    if before is not None and before != now:   # docs/FORMATS.md, "Resume": bit for bit needs the same count
        lines.append(f"resumed on {now} CPU threads, trained on {before}: the run goes on equal to an uninterrupted "
                     f"one up to float rounding (bit for bit: OMP_NUM_THREADS={before})")
    return lines + [f"wrote {res['checkpoint']} (iteration {res['iteration']})" + "".join(f", {p}" for p in files)]
