"""What a person watching a training run sees besides log.csv (reflow6d.train calls it):

- validation every train.val_every iterations on a fixed subset of held-out crops (the first train.val_targets
  test targets of a pack: the training pack's own, or train.val_data), scored with the project's BOP metrics:
  OUT/val.csv, and OUT/best.pt (the best-scoring weights, without the optimiser);
- an exponential moving average of the weights (train.ema, torch.optim.swa_utils), scored beside the raw ones;
- TensorBoard event files in the run folder (every logged scalar, validation, a few predicted maps):
  `tensorboard --logdir runs/`.
"""
from __future__ import annotations

import copy
import csv
from pathlib import Path

import numpy as np

from matting_render.errors import InputError

VAL_FIELDS = ["iteration", "weights", "AR", "ADD(-S) 0.1d", "re_median_deg", "te_median_mm", "targets"]


class Validator:
    """Scores a network on the first `n_targets` test targets of a pack (PackTest), once per call."""

    def __init__(self, pack, n_targets: int, device):
        from .evaluate import PackTest

        self.test, self.device = PackTest(pack, n_targets), device

    def score(self, model, cfg, obj_ids) -> dict:
        from .infer import Predictor

        # a copy: the predictor switches its network to eval mode and NHWC, which must not touch the run's
        predictor = Predictor(copy.deepcopy(model), cfg, obj_ids, self.device, runtime="torch")
        result = self.test.score(self.test.estimates([predictor], progress=False), vsd=True, progress=False)
        return {"AR": result["AR"], "ADD(-S) 0.1d": result["ADD(-S)"]["0.1"],
                "re_median_deg": result["re_deg"]["median"], "te_median_mm": result["te_mm"]["median"],
                "targets": result["n_targets"]}


def validation_pack(cfg, train_pack, data_root):
    """The pack validation reads (train.val_data, else the training pack), or None with validation off."""
    tc = cfg.train
    if not tc.val_every:
        return None
    if tc.val_data:
        from .pack import read_pack

        if not Path(tc.val_data).is_file():
            raise InputError(tc.val_data, "train.val_data: not a pack file (`reflow6d pack` writes one)")
        return read_pack(tc.val_data)
    if train_pack is None:
        raise InputError(data_root, "train.val_every: validation scores a pack's test crops: train from a pack "
                                    "(`reflow6d pack`) or set train.val_data: PACK")
    return train_pack


def make_ema(model, decay: float):
    """An EMA of `model`'s weights and buffers (BatchNorm statistics too), or None for decay 0."""
    if not decay:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


class ValLog:
    """OUT/val.csv: one row per scored set of weights (raw, ema). Reopened on resume, rows after the checkpoint
    dropped; `best` is the best AR logged so far (best.pt holds those weights)."""

    def __init__(self, path, start: int):
        self.path = Path(path)
        rows = []
        if start and self.path.is_file():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= start]
        self._write_header(rows)
        self.best = max((float(r["AR"]) for r in rows if r.get("AR") not in ("", None)), default=-1.0)

    def _write_header(self, rows) -> None:
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=VAL_FIELDS)
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=VAL_FIELDS, extrasaction="ignore").writerow(row)


class TensorBoardLog:
    """Event files in the run folder; a no-op where tensorboard is not installed (the learner machine)."""

    def __init__(self, out_dir, enabled: bool = True):
        self.writer = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self.writer = SummaryWriter(log_dir=str(out_dir))

    def scalars(self, row: dict, step: int, prefix: str = "") -> None:
        if self.writer is None:
            return
        for k, v in row.items():
            if k == "iteration" or not isinstance(v, (int, float)) or isinstance(v, bool):
                continue
            group = "grad_share" if k.startswith("gshare_") else "train"
            name = k[len("gshare_"):] if k.startswith("gshare_") else k
            self.writer.add_scalar(f"{prefix or group}/{name}", v, step)

    def maps(self, out: dict, batch: dict, step: int, n: int = 4) -> None:
        """Predicted and GT mask, rho and flow (the colour wheel, matting_render.flowviz) of the first n crops."""
        if self.writer is None:
            return
        from matting_render.matte.flowviz import flow_to_color

        for key in ("mask", "rho"):
            if key in out:
                pair = np.concatenate([_grey(out[key][:n]), _grey(batch[key][:n])], axis=2)   # prediction | GT
                self.writer.add_images(f"maps/{key}", pair, step, dataformats="NHWC")
        if "flow" in out:
            pred, gt = (f[:n].detach().float().cpu().numpy().transpose(0, 2, 3, 1) for f in (out["flow"],
                                                                                              batch["flow"]))
            scale = max(float(np.abs(gt).max()), 1e-6)
            rows = [np.concatenate([flow_to_color(p, max_flow=scale), flow_to_color(g, max_flow=scale)], axis=1)
                    for p, g in zip(pred, gt)]
            self.writer.add_images("maps/flow", np.stack(rows), step, dataformats="NHWC")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _grey(x) -> np.ndarray:
    a = x.detach().float().cpu().numpy().transpose(0, 2, 3, 1)
    return np.repeat(np.clip(a, 0.0, 1.0), 3, axis=-1)


class Watch:
    """Validation (val.csv, best.pt), the EMA's scores beside the raw weights, and TensorBoard, for one run (rank
    0). `save_best(weights_module, iteration, scores)` writes best.pt (checkpoint.save_checkpoint without optimiser)."""

    def __init__(self, out_dir, cfg, start: int, validator: Validator | None, ema, save_best):
        self.cfg, self.validator, self.ema, self.save_best = cfg, validator, ema, save_best
        self.tb = TensorBoardLog(out_dir, cfg.train.tensorboard)
        self.val = ValLog(Path(out_dir) / "val.csv", start) if validator is not None else None

    def logged(self, row: dict, step: int) -> None:
        self.tb.scalars(row, step)

    def due(self, done: int, end: int) -> bool:
        every = self.cfg.train.val_every
        return self.validator is not None and (done % every == 0 or done == end)

    def validate(self, model, obj_ids, done: int, out: dict, batch: dict) -> dict:
        """Score the raw weights (and the EMA's), log them, keep the best in best.pt; returns the raw scores."""
        self.tb.maps(out, batch, done)
        candidates = [("raw", model)] + ([("ema", self.ema.module)] if self.ema is not None else [])
        first = None
        for name, weights in candidates:
            scores = self.validator.score(weights, self.cfg, obj_ids)
            row = {"iteration": done, "weights": name, **scores}
            self.val.write(row)
            self.tb.scalars({k: v for k, v in scores.items() if k != "targets"}, done, prefix=f"val_{name}")
            if scores["AR"] is not None and scores["AR"] > self.val.best:
                self.val.best = scores["AR"]
                self.save_best(weights, done, row)
            first = first or scores
        return first

    def close(self) -> None:
        self.tb.close()
