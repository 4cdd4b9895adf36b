"""The checkpoint format (`last.pt`, `best.pt`), its one writer and reader: what `train` saves and `evaluate` /
`predict` / `--resume` read. A checkpoint is a torch file of plain data and tensors: format, config (the full
resolved training config), obj_ids, state_dict, iteration, t_unit, the objects' names and models_info fingerprint
(OBJECT_FIELDS), and for resuming the optimiser, the schedule, the data stream (under torchrun each rank's) and
the EMA. `reflow6d export` writes the weights-only part (export_checkpoint). docs/FORMATS.md.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np

from matting_render import bop, io
from matting_render.errors import InputError

FORMAT = "reflow6d/1"
# fields that name its objects (save_checkpoint's `objects`, checked by infer.Predictor.check_objects)
OBJECT_FIELDS = ("obj_names", "models_info", "models_info_sha256")


def canonical(x):
    """A models_info value made comparable across writers: numbers as floats rounded to 9 significant digits
    (1 and 1.0, or last-bit noise, are the same), dict keys as strings."""
    if isinstance(x, dict):
        return {str(k): canonical(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [canonical(v) for v in x]
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, float, np.number)):
        return float(f"{float(x):.9g}")
    return str(x)


def models_fingerprint(entries: dict) -> str:
    """sha256 (hex) of the canonical JSON (sorted keys, no spaces) of {obj_id: models_info entry}."""
    text = json.dumps({str(int(k)): canonical(v) for k, v in entries.items()}, sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def read_checkpoint(path, device="cpu", purpose: str = "") -> dict:
    """torch.load of a checkpoint (tensors and plain data only), or one InputError line: torch's own messages for
    a truncated or foreign file run over several lines and advise unsafe loading."""
    import torch

    try:
        with warnings.catch_warnings():   # torch warns about foreign pickles before failing on them: noise here
            warnings.simplefilter("ignore")
            return torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 -- truncated zip, pickle errors, foreign formats
        raise InputError(path, f"cannot read checkpoint{purpose}: truncated, damaged or not a reflow6d checkpoint "
                               f"({type(e).__name__})") from None


def checkpoint_objects(root, obj_ids) -> dict:
    """What a checkpoint stores to recognise its objects (reflow6d.train.save_checkpoint's `objects`):
    {"obj_names": {obj_id: name} (models/objects.yaml; ids without a name left out), "models_info": {obj_id:
    canonical models_info entry}, "models_info_sha256": models_fingerprint of those entries}."""
    infos = bop.read_models_info(root)
    return objects_record({int(o): bop.model_info(infos, o, root) for o in obj_ids}, bop.object_names(root), obj_ids)


def objects_record(infos: dict, names: dict, obj_ids) -> dict:
    """checkpoint_objects from models_info entries ({obj_id: entry}) and names ({obj_id: name}) already read (a
    pack stores them)."""
    entries = {int(o): canonical(infos[int(o)]) for o in obj_ids}
    return {"obj_names": {o: names[o] for o in entries if o in names}, "models_info": entries,
            "models_info_sha256": models_fingerprint(entries)}


# ------------------------------------------------------------------------------------------------ checkpoints
def save_checkpoint(path, model, cfg, obj_ids, iteration, optimizer=None, scheduler=None,
                    objects: dict | None = None, stream=None, ema=None,
                    extra: dict | None = None) -> None:
    """`model` at `iteration` of a run with config `cfg` (reflow6d.config.Config) on objects `obj_ids`.
    `objects`: checkpoint_objects(dataset root, obj_ids), the object names and models_info fingerprint that
    `evaluate` / `predict` check a dataset against (None: not stored, the checkpoint cannot be checked). `stream`
    (reflow6d.train.DataStream): the training data's position and generators, for an exact --resume. `ema`: the
    AveragedModel of the weights (train.ema), resumed with them. `extra`: more keys (best.pt: its validation)."""

    from .data import T_UNIT

    state = {"format": FORMAT, "config": cfg.to_dict(), "obj_ids": list(obj_ids),
             "state_dict": model.state_dict(), "iteration": int(iteration), "t_unit": T_UNIT}
    state.update({k: objects[k] for k in OBJECT_FIELDS if k in (objects or {})})
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
        state["scheduler"] = scheduler.state_dict()
    if stream is not None:
        state["data_stream"] = stream.state()
    if ema is not None:
        state["ema_state_dict"] = ema.state_dict()
    state.update(extra or {})
    torch_save(state, path)


class _KeepWriteError:
    """The file torch.save writes through, keeping the OSError of a failed write: torch's zip writer turns it into
    a RuntimeError ("unexpected pos ...") that names neither the file nor the reason (a full disk)."""

    def __init__(self, f):
        self.f, self.error = f, None

    def write(self, data):
        try:
            return self.f.write(data)
        except OSError as e:
            self.error = e
            raise

    def flush(self):
        self.f.flush()


def torch_save(obj, path) -> None:
    """torch.save into `path` atomically (io.atomic_target); a failed write is the OSError naming `path`."""
    import torch

    with io.atomic_target(path) as tmp, open(tmp, "wb") as f:
        out = _KeepWriteError(f)
        try:
            torch.save(obj, out)
        except RuntimeError:
            if out.error is None:
                raise
            raise OSError(out.error.errno, out.error.strerror, str(path)) from None


# what an exported checkpoint keeps: what evaluate / predict need (infer.Predictor.from_checkpoint), no optimiser,
# schedule, data stream or EMA
EXPORT_FIELDS = ("format", "config", "obj_ids", "state_dict", "iteration", "t_unit") + OBJECT_FIELDS


def export_checkpoint(path, out) -> dict:
    """Write `out`, the weights-only copy of checkpoint `path` (EXPORT_FIELDS and "weights_only": True), which
    `evaluate` and `predict` read as they read `path` and `--resume` refuses. Returns it."""

    path, out = Path(path), Path(out)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    if out.resolve() == path.resolve():
        raise InputError(out, "is the checkpoint itself: give another --out")
    st = read_checkpoint(path)
    if not isinstance(st, dict) or {"config", "obj_ids", "state_dict"} - set(st):
        raise InputError(path, "not a reflow6d checkpoint (needs config, obj_ids, state_dict)")
    slim = {k: st[k] for k in EXPORT_FIELDS if k in st} | {"weights_only": True}
    torch_save(slim, out)
    return slim
