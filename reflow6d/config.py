"""Typed, validated ReFlow6D training config (`configs/reflow6d*.yaml`), documented key by key in docs/CONFIG.md.

No torch here (`reflow6d --help` imports this module): model.py, data.py, losses.py and train.py import their
section dataclasses from it. A config is a mapping of four sections (model, data, loss, train); a missing key takes
the dataclass default. Every value is checked by FIELDS (type, range, choice), then the cross-field checks of
`check`; each problem is one `InputError(source, "section.key: problem")`, where source is the YAML file, the
`--set SECTION.KEY=VALUE` text or the command-line option the value came from. A YAML file may start from another
one with `base: FILE` (relative to the including file; mappings merge key by key, the including file wins).
"""
from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass, field

from matting_render.config_tree import read_config_file, resolve_config, with_overrides
from matting_render.errors import InputError
from matting_render.validation import boolean, check_keys, choice, err, number, section, string

MODES = ("refractive", "geometric")
AMP_MODES = ("none", "bf16")
PNP_FLOW = ("raw", "tanh")
FLOW_UNITS = ("px", "map")
PNP_INIT = ("torch", "gdrn")
RESNETS = ("resnet18", "resnet34")
ABLATIONS = ("no_flow", "no_rho", "no_composite", "geometric")
RGB_CODECS = ("png", "jpeg")    # how a pack stores its RGB windows (reflow6d.pack; `reflow6d pack --rgb`)
BACKBONE_STRIDE = 32


@dataclass
class ModelConfig:
    backbone: str = "resnet18"     # resnet18 | resnet34 (torch-only) | timm:<name>[.<tag>] (e.g. timm:convnext_base)
    backbone_ckpt: str = ""        # optional torchvision / timm state-dict file for the backbone (wins over pretrained)
    pretrained: bool = False       # ImageNet weights from the local cache (timm: Hugging Face hub cache; resnet18/34:
    #                                torch hub's torchvision file); nothing is downloaded
    head_channels: int = 256
    mode: str = "refractive"       # refractive | geometric (GDR-Net xyz baseline)
    use_flow: bool = True          # ablation switches: drop flow / rho from head, losses and Patch-PnP
    use_rho: bool = True
    class_aware: bool = True       # mask / flow / rho / regions / xyz per object (GDRNPP's *_CLASS_AWARE)
    pnp_coord2d: bool | str = "auto"  # 2D image coordinates into Patch-PnP; auto: geometric yes, refractive no
    pnp_mask: bool | str = "auto"     # the mask into Patch-PnP; auto: refractive yes (ReFlow6D), geometric no
    n_regions: int = 64            # surface regions (farthest-point samples): head classes and training targets
    pnp_flow: str = "tanh"         # flow into Patch-PnP: tanh (bounded, scale-free: tanh(8f / map)) | raw (map pixels)
    pnp_init: str = "torch"        # Patch-PnP init: torch (PyTorch's default) | gdrn (normal 0.001, FCs r / t 0.01)
    pnp_detach: bool = False       # stop the pose losses' gradient at Patch-PnP's input (maps learn from their own)


BBOX_TYPES = ("amodal_clip", "amodal", "visib")   # GDRNPP's MODEL.BBOX_TYPE, the box training crops centre on


@dataclass
class DataConfig:
    split: str = "train_pbr"
    input_res: int = 256          # crop side in network input pixels; maps are input_res / 4
    pad_scale: float = 1.5
    dzi_scale: float = 0.25       # training jitter: side *= 1 + dzi_scale U(-1, 1)
    dzi_shift: float = 0.25       # centre += dzi_shift U(-1, 1) * (w, h)
    bbox_type: str = "amodal_clip"  # training box: amodal bbox_obj clipped to the image | amodal | visib
    min_visib: float = 0.3        # GDRNPP FILTER_VISIB_THR: instances with visib_fract <= this are skipped
    color_jitter: float = 0.0     # probability of GDRNPP's colour sequence (COLOR_AUG_PROB 0.8); 0: the authors'
    bg_replace: float = 0.0       # probability of replacing the background through the GT matte; 0: the authors'
    bg_folder: str = ""           # photos for backgrounds; empty = procedural
    bg_bank: int = 512            # training backgrounds drawn from a bank of this many (8 orientations each); 0: fresh
    n_model_points: int = 3000
    cache: bool = False           # keep decoded frames in memory (small datasets, overfitting)
    num_workers: int = 0
    augment: bool = True          # False: test-time crops (no jitter, no colour, no background replacement)


@dataclass
class LossConfig:
    mask: float = 1.0
    flow: float = 1.0
    rho: float = 1.0
    region: float = 1.0
    xyz: float = 1.0          # geometric baseline only
    rot: float = 1.0          # symmetry-aware point matching on R
    centroid: float = 1.0     # L1 on SITE (dx, dy)
    z: float = 1.0            # L1 on SITE dz
    composite: float = 1.0
    no_composite: bool = False  # ablation switch: drop the compositing loss
    flow_unit: str = "map"    # the flow term's unit: map (fractions of the map side) | px (output-map pixels)
    max_sym_disc_step: float = 0.01  # bop_toolkit's: the farthest vertex moves <= 0.01 d per step (1.14 deg)


@dataclass
class TrainConfig:
    iterations: int = 40000
    batch_size: int = 8            # per process (torchrun: each GPU takes batch_size)
    lr: float = 8e-4               # the reference configs' Ranger lr (the paper's text says 1e-4)
    weight_decay: float = 0.01
    warmup_iters: int = 1000
    warmup_factor: float = 0.001
    anneal_point: float = 0.72     # flat until this fraction of the iterations, then cosine to 0
    log_every: int = 10
    ckpt_every: int = 1000
    seed: int = 0
    device: str = "auto"           # auto | cpu | cuda | cuda:N
    amp: str = "none"              # none | bf16: the forward pass under bf16 autocast (losses in float32)
    channels_last: bool = True     # NHWC convolutions (what training always ran before the switch)
    pnp_gt_iters: int = 0          # Patch-PnP reads the GT maps for the first N iterations (a warm start on exact maps)
    grad_share_every: int = 100    # log each loss term's share of the backbone's gradient every N iterations (0: off)
    val_every: int = 0             # score the validation subset every N iterations and at the end (0: off)
    val_data: str = ""             # a pack whose test crops validate; empty: the training pack's own
    val_targets: int = 50          # the first N test targets of that pack (a fixed subset)
    ema: float = 0.0               # decay of an EMA of the weights, scored beside them (0: off; e.g. 0.999)
    tensorboard: bool = True       # event files in the run folder (`tensorboard --logdir runs/`)


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        """The full nested dict (every key), as written to the run's config.yaml and stored in checkpoints."""
        return dataclasses.asdict(self)


SECTIONS = {"model": ModelConfig, "data": DataConfig, "loss": LossConfig, "train": TrainConfig}


# ------------------------------------------------------------------------------------------------ per-key checks
def _int(lo=None, hi=None):
    return lambda P, w, v: number(P, w, v, int, lo, hi)


def _float(lo=None, hi=None, lo_open=False, hi_open=False):
    def convert(P, w, v):
        if isinstance(v, str):  # YAML 1.1 reads 1e-4 (no dot) as a string
            try:
                v = float(v)
            except ValueError:
                pass
        return number(P, w, v, float, lo, hi, lo_open, hi_open)

    return convert


def _str(nonempty=False):
    return lambda P, w, v: string(P, w, v, nonempty=nonempty, none_as_empty=not nonempty)


def _choice(options):
    return lambda P, w, v: choice(P, w, v, options)


def _bool(P, w, v):
    return boolean(P, w, v)


def _backbone(P, w, v):
    v = string(P, w, v, nonempty=True)
    if v not in RESNETS and not (v.startswith("timm:") and len(v) > len("timm:")):
        raise err(P, w, f"expected {', '.join(RESNETS)} or timm:<name>, got {v!r}")
    return v


def _head_channels(P, w, v):
    v = number(P, w, v, int, 4)
    groups = min(32, v // 4)  # the head's GroupNorm (model.conv_gn)
    if v % groups:
        raise err(P, w, f"GroupNorm needs it divisible by min(32, {v} // 4) = {groups}, got {v} "
                        "(use a multiple of 32)")
    return v


def _input_res(P, w, v):
    v = number(P, w, v, int, BACKBONE_STRIDE)
    if v % BACKBONE_STRIDE:
        raise err(P, w, f"must be a multiple of {BACKBONE_STRIDE} (the backbone's stride), got {v}")
    return v


def _device(P, w, v):
    v = string(P, w, v, nonempty=True)
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", v):
        raise err(P, w, f"expected auto, cpu, cuda or cuda:N, got {v!r}")
    return v


def _bool_or_auto(P, w, v):
    if v == "auto" or isinstance(v, bool):
        return v
    raise err(P, w, f"expected true, false or auto, got {v!r}")


_PROBABILITY = _float(0.0, 1.0)
_WEIGHT = _float(0.0)
# section -> key -> converter(path, "section.key", value); tests check that it covers every dataclass field
FIELDS = {
    "model": {"backbone": _backbone, "backbone_ckpt": _str(), "pretrained": _bool, "head_channels": _head_channels,
              "mode": _choice(MODES), "use_flow": _bool, "use_rho": _bool, "class_aware": _bool,
              "pnp_coord2d": _bool_or_auto, "pnp_mask": _bool_or_auto, "n_regions": _int(1),
              "pnp_flow": _choice(PNP_FLOW), "pnp_init": _choice(PNP_INIT), "pnp_detach": _bool},
    "data": {"split": _str(nonempty=True), "input_res": _input_res, "pad_scale": _float(0.0, lo_open=True),
             "dzi_scale": _float(0.0, 1.0, hi_open=True), "dzi_shift": _float(0.0),
             "bbox_type": _choice(BBOX_TYPES), "min_visib": _PROBABILITY,
             "color_jitter": _PROBABILITY, "bg_replace": _PROBABILITY, "bg_folder": _str(), "bg_bank": _int(0),
             "n_model_points": _int(1), "cache": _bool, "num_workers": _int(0), "augment": _bool},
    "loss": {**{k: _WEIGHT for k in ("mask", "flow", "rho", "region", "xyz", "rot", "centroid", "z", "composite")},
             "no_composite": _bool, "max_sym_disc_step": _float(0.0, 1.0, lo_open=True),
             "flow_unit": _choice(FLOW_UNITS)},
    "train": {"iterations": _int(0), "batch_size": _int(1), "lr": _float(0.0, lo_open=True),
              "weight_decay": _float(0.0), "warmup_iters": _int(0), "warmup_factor": _float(0.0, 1.0),
              "anneal_point": _float(0.0, 1.0), "log_every": _int(1), "ckpt_every": _int(1),
              "seed": _int(0, 2 ** 31 - 1), "device": _device, "amp": _choice(AMP_MODES),
              "channels_last": _bool, "pnp_gt_iters": _int(0), "grad_share_every": _int(0),
              "val_every": _int(0), "val_data": _str(), "val_targets": _int(1), "ema": _float(0.0, 1.0, hi_open=True),
              "tensorboard": _bool},
}


# ------------------------------------------------------------------------------------------------ cross-field checks
# each loss term and the maps the network must predict for it: the one rule behind losses.compute_losses and
# active_loss_terms (an ablated map takes every loss that uses it along; the composite needs flow and rho)
LOSS_TERM_MAPS = {"mask": (), "flow": ("flow",), "rho": ("rho",), "xyz": ("xyz",), "region": (), "rot": (),
                  "centroid": (), "z": (), "composite": ("flow", "rho")}


def predicted_maps(cfg: ModelConfig) -> set[str]:
    """The maps a model of this config predicts besides mask and regions (model.head_layout follows it)."""
    if cfg.mode == "geometric":
        return {"xyz"}
    return {k for k, on in (("flow", cfg.use_flow), ("rho", cfg.use_rho)) if on}


def loss_term_applies(term: str, maps, loss: LossConfig) -> bool:
    """A term exists for a model predicting `maps` (whatever its weight)."""
    return set(LOSS_TERM_MAPS[term]) <= set(maps) and not (term == "composite" and loss.no_composite)


def active_loss_terms(cfg: Config) -> list[str]:
    """The loss terms this model can produce (losses.compute_losses), whatever their weights."""
    maps = predicted_maps(cfg.model)
    return [t for t in LOSS_TERM_MAPS if loss_term_applies(t, maps, cfg.loss)]


def check(cfg: Config, path) -> None:
    """Constraints between keys, each certain to break training: raises InputError naming the key."""
    if cfg.data.n_model_points < cfg.model.n_regions:
        raise err(path, "data.n_model_points", f"must be >= model.n_regions ({cfg.model.n_regions}): the region "
                                               f"centres are drawn from these points, got {cfg.data.n_model_points}")
    terms = active_loss_terms(cfg)
    if not any(getattr(cfg.loss, k) > 0 for k in terms):
        raise err(path, "loss", f"every loss term of this model ({', '.join(terms)}) has weight 0: nothing to train")


# ------------------------------------------------------------------------------------------------ reading
def config_from_dict(d, path="config", cross_checks: bool = True) -> Config:
    """Nested dict -> Config. Unknown sections or keys, wrong types, values out of range and (with
    `cross_checks`) inconsistent keys are InputErrors naming `path` and the key."""
    if d is None:
        d = {}
    if not isinstance(d, dict):
        raise InputError(path, "config must be a mapping of sections (model, data, loss, train)")
    check_keys(path, "", d, Config)
    if isinstance(d.get("data"), dict) and "n_regions" in d["data"]:   # configs from before it was declared once
        raise err(path, "data.n_regions", "unknown key: set model.n_regions (the data loader uses the model's)")
    parts = {}
    for name, cls in SECTIONS.items():
        convert = {k: functools.partial(fn, path) for k, fn in FIELDS[name].items()}
        parts[name] = section(path, name, d.get(name), cls, convert)
    cfg = Config(**parts)
    if cross_checks:
        check(cfg, path)
    return cfg


# keys whose default changed after checkpoints without them were written, at the value those runs behaved as:
# the network's input (model.pnp_flow) and the training loss (loss.flow_unit, which a resume continues)
BEFORE_KEYS_EXISTED = {"model": {"pnp_flow": "raw"}, "loss": {"flow_unit": "px"}}


def with_keys_before(d: dict) -> dict:
    """A checkpoint's config mapping with BEFORE_KEYS_EXISTED filled in where it lacks them."""
    out = dict(d)
    for name, keys in BEFORE_KEYS_EXISTED.items():
        if isinstance(out.get(name), dict):
            out[name] = {**keys, **out[name]}
    return out


def config_from_checkpoint(d, path) -> Config:
    """The config stored in a checkpoint (per-key checks only: it was trained already). Checkpoints from before
    n_regions was declared once also hold data.n_regions: dropped when it equals model.n_regions; loss keys
    that training alone reads and that were renamed since (loss.sym_step_deg) are dropped."""
    if isinstance(d, dict):   # keys added since, as the run then was
        d = with_keys_before(d)
    if isinstance(d, dict) and isinstance(d.get("loss"), dict) and "sym_step_deg" in d["loss"]:
        d = dict(d, loss={k: v for k, v in d["loss"].items() if k != "sym_step_deg"})
    if isinstance(d, dict) and isinstance(d.get("data"), dict) and "n_regions" in d["data"]:
        data = dict(d["data"])
        old = data.pop("n_regions")
        model = d.get("model") if isinstance(d.get("model"), dict) else {}
        new = model.get("n_regions", ModelConfig.n_regions)
        if old != new:
            raise err(path, "data.n_regions", f"{old} differs from model.n_regions {new}")
        d = dict(d, data=data)
    return config_from_dict(d, path, cross_checks=False)


def load_config(path, overrides=(), settings=()) -> Config:
    """YAML file (and its `base:` chain) + `overrides` ('SECTION.KEY=VALUE' texts of --set, values parsed as YAML)
    + `settings` ((label, 'SECTION.KEY', value) of typed command-line options) -> validated Config. A bad value
    is an InputError naming its source: the file, `--set SECTION.KEY=VALUE`, or the option's label."""
    path = resolve_config(path, "train")
    return config_with_overrides(read_config_file(path), path, overrides, settings)


def config_with_overrides(d: dict, source, overrides=(), settings=(), parse_value=None) -> Config:
    """load_config's work on a config mapping already read (`source` names it in errors). `parse_value(raw,
    source, key)` reads an override's value: YAML by default, config_tree.json_value where PyYAML is missing."""
    return with_overrides(dict(d), overrides, settings, lambda m, label: config_from_dict(m, label or source),
                          parse_value)


def apply_ablations(cfg: Config, ablations) -> Config:
    """Switch `cfg` (in place) to the ablations named (ABLATIONS); returns it."""
    for a in ablations:
        if a == "no_flow":
            cfg.model.use_flow = False
        elif a == "no_rho":
            cfg.model.use_rho = False
        elif a == "no_composite":
            cfg.loss.no_composite = True
        elif a == "geometric":
            cfg.model.mode = "geometric"
        else:
            raise InputError(a, f"unknown ablation (known: {', '.join(ABLATIONS)})")
    return cfg
