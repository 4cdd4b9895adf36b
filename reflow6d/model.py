"""ReFlow6D network: backbone -> refractive head (mask, flow, rho, regions) -> Patch-PnP (rot6d, SITE).

As GDRNPP / the authors' ReFlow6D code (../shared/REFERENCE.md, docs/MODEL.md lists what differs and why):
- head (`TopDownMaskXyzRegionHead` / `TopDownMaskFlowRhoRegionHead`): deconv k3 s2 + GN + GELU, 2 x conv3x3-GN-GELU,
  then twice (bilinear x2 with align_corners=True, 2 x conv3x3-GN-GELU): 6 convs after the deconv, a 1x1 output
  conv; maps at input / 4. Init as GDRN: convs normal(std 0.001), GroupNorm 1 / 0, output conv normal(std 0.01).
- class-aware outputs (`model.class_aware`): mask, flow, rho, regions (xyz) per object; each sample takes the
  channels of its own object (`obj_index`).
- Patch-PnP: 3 x (conv3x3 s2, 128, GN, GELU), FC 1024, FC 256, rot6d (6) + SITE (3). Its input (`pnp_layout`):
  softmax over the foreground regions, the maps, the mask (ReFlow6D), the 2D coordinates.
- geometric baseline (GDR-Net, `model.mode: geometric`): xyz maps (no squashing) instead of flow and rho, given to
  Patch-PnP in model coordinates (metres, denormalised with the object's box), 2D coordinates on.
"""
from __future__ import annotations

import functools
import logging
import os
import sys
import warnings
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from matting_render.errors import InputError

from . import geometry
from .config import BACKBONE_STRIDE, ModelConfig, predicted_maps

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# torchvision's ImageNet files for the torch-only ResNets (IMAGENET1K_V1), looked for in torch hub's cache
TORCHVISION_WEIGHTS = {"resnet18": "resnet18-f37072fd.pth", "resnet34": "resnet34-b627a593.pth"}
HEAD_CONVS = 6           # conv3x3-GN-GELU blocks after the deconv (GDRNPP: 2 per stage, 3 stages)
MM_PER_M = 1000.0        # xyz reaches Patch-PnP in metres, as GDRNPP's extents are
PNP_FLOW_SCALE = 0.125   # model.pnp_flow tanh: flow / (this x map_res); 1/8 of the crop (4 px at map 32, about the
#                          90th percentile of |flow| on the single-object data) maps to tanh(1) = 0.76


# ------------------------------------------------------------------------------------------------ backbone
class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet(nn.Module):
    """ResNet-18/34 trunk, parameter names as torchvision's (so its checkpoint files load), stride 32."""

    LAYERS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}

    def __init__(self, name: str):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, (n, c) in enumerate(zip(self.LAYERS[name], (64, 128, 256, 512))):
            blocks = [BasicBlock(cin if j == 0 else c, c, (1 if i == 0 else 2) if j == 0 else 1) for j in range(n)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            cin = c
        self.out_channels = 512

    def forward(self, x):
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


_TORCHVISION_OP_STUBS = []   # keeps the torch.library definitions of import_timm alive


def import_timm():
    """timm, importable beside this project's CPU torch (InputError when timm or torchvision is not installed).

    PyPI's torchvision wheels are CUDA builds: their C++ ops (torchvision/_C.so) link libtorch_cuda, so beside the
    CPU torch they do not load, and torchvision 0.28's import then stops at an unguarded fake-kernel registration
    ("operator torchvision::nms does not exist"). timm needs only torchvision's Python parts (transforms,
    FrozenBatchNorm2d): on that error the two op schemas the registration needs are declared and the import is
    retried. torchvision.ops.nms itself then raises torchvision's "Couldn't load custom C++ ops" if ever called.
    """
    try:
        import timm
        return timm
    except ModuleNotFoundError as e:
        raise InputError("timm", f"timm backbones need timm and torchvision ({e}; `make setup` installs them, "
                                 "pinned in requirements.txt)") from None
    except RuntimeError as e:
        if "torchvision::" not in str(e):
            raise
    lib = torch.library.Library("torchvision", "DEF")
    for op in ("nms", "qnms"):
        lib.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _TORCHVISION_OP_STUBS.append(lib)
    for name in [m for m in sys.modules if m.split(".")[0] in ("torchvision", "timm")]:
        del sys.modules[name]   # the half-imported packages
    import timm
    return timm


@functools.cache
def _timm_pretrained_cfg(name: str):
    """timm's pretrained cfg of `name` (arch or arch.tag; None for an architecture without one)."""
    timm = import_timm()
    if not timm.is_model(name):
        raise InputError(f"timm:{name}", "unknown timm model (timm.list_models() lists the names)")
    try:
        return timm.models.get_pretrained_cfg(name)
    except RuntimeError as e:   # a tag the architecture does not have
        raise InputError(f"timm:{name}", str(e)) from None


def input_normalisation(cfg: ModelConfig) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(mean, std) per RGB channel that the backbone expects of an image in [0, 1]: x = (rgb - mean) / std.
    timm backbones: their pretrained cfg's (the weights' own, e.g. 0.5 / 0.5 for Inception); resnet18/34:
    ImageNet's, as torchvision's weights."""
    if cfg.backbone.startswith("timm:"):
        pc = _timm_pretrained_cfg(cfg.backbone[5:])
        if pc is not None and pc.mean and pc.std:
            return tuple(float(v) for v in pc.mean), tuple(float(v) for v in pc.std)
    return IMAGENET_MEAN, IMAGENET_STD


def pretrained_weights_file(backbone: str) -> Path:
    """The cached ImageNet weights of `backbone` (nothing is downloaded): timm's from the Hugging Face hub cache
    (or torch hub's, for timm cfgs with a URL only), the torch-only ResNets' torchvision file from torch hub's.
    InputError naming where the file is expected when it is not there."""
    hub = Path(torch.hub.get_dir()) / "checkpoints"
    if backbone in TORCHVISION_WEIGHTS:
        f = hub / TORCHVISION_WEIGHTS[backbone]
        if f.is_file():
            return f
        raise InputError(f, f"ImageNet weights of {backbone} (torchvision) not found and nothing can be downloaded "
                            "here: put the file there or set model.backbone_ckpt: FILE")
    name = backbone[5:]
    pc = _timm_pretrained_cfg(name)
    if pc is None or not (pc.hf_hub_id or pc.url):
        raise InputError(backbone, "timm has no pretrained weights for it: set model.pretrained: false or "
                                   "model.backbone_ckpt: FILE")
    expected = url_file = hub / os.path.basename(urlparse(pc.url or "").path)
    if pc.hf_hub_id:
        from huggingface_hub import constants, try_to_load_from_cache

        repo, _, revision = pc.hf_hub_id.partition("@")
        for filename in ("model.safetensors", "pytorch_model.bin"):   # timm's order
            hit = try_to_load_from_cache(repo, filename, cache_dir=constants.HF_HUB_CACHE, revision=revision or None)
            if isinstance(hit, str):
                return Path(hit)
        expected = Path(constants.HF_HUB_CACHE) / f"models--{repo.replace('/', '--')}"
    if pc.url and url_file.is_file():   # timm's old cache (torch hub), for cfgs with a URL
        return url_file
    raise InputError(expected, f"ImageNet weights of {backbone} ({pc.hf_hub_id or pc.url}) not in the cache and "
                               "nothing can be downloaded here: put them there (model.safetensors, as "
                               "`hf download` writes it) or set model.backbone_ckpt: FILE")


class _MissingKeys(logging.Handler):
    """Collects the "Missing keys (...)" report of timm's (non-strict, for features_only) pretrained loader."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.missing: list[str] = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Missing keys ("):
            self.missing.append(msg[len("Missing keys ("):msg.find(")")])


def _timm_features_with_weights(timm, name: str, weights, kw: dict):
    """timm.create_model with `weights` through timm's own loader (its checkpoint filter, classifier dropped);
    RuntimeError when the file leaves any of the model's tensors unset (timm only logs that for features_only)."""
    logger, report = logging.getLogger("timm.models._builder"), _MissingKeys()
    level = logger.level
    logger.addHandler(report)
    logger.setLevel(logging.INFO)
    try:
        net = timm.create_model(name, pretrained=True, pretrained_cfg_overlay={"file": str(weights)}, **kw)
    finally:
        logger.removeHandler(report)
        logger.setLevel(level)
    if report.missing:
        keys = report.missing[0].split(", ")
        raise RuntimeError(f"{len(keys)} tensors missing from the file, e.g. {keys[0]}")
    return net


class TimmBackbone(nn.Module):
    """A timm model's last feature stage (features_only, GDRNPP's out_indices=(3,) for ConvNeXt), stride 32.
    `weights`: a state-dict file: a timm / hub checkpoint of the classifier (timm's loader), or a state dict of
    this features-only net (by name)."""

    def __init__(self, name: str, weights=None):
        super().__init__()
        timm = import_timm()
        _timm_pretrained_cfg(name)   # unknown names and tags: InputError
        kw = dict(features_only=True, out_indices=(-1,))
        try:
            self.net = timm.create_model(name, pretrained=False, **kw)
        except (RuntimeError, KeyError, ValueError, AssertionError) as e:
            raise InputError(f"timm:{name}", f"cannot build its features ({e})") from None
        self.out_channels = self.net.feature_info.channels()[-1]
        self.stride = self.net.feature_info.reduction()[-1]
        if self.stride != BACKBONE_STRIDE:
            raise InputError(f"timm:{name}", f"its last feature stage has stride {self.stride}; the head needs "
                                             f"{BACKBONE_STRIDE} (maps at input / 4)")
        if weights is not None:
            try:
                self.net = _timm_features_with_weights(timm, name, weights, kw)
            except (RuntimeError, KeyError, ValueError) as e:
                reason = (str(e).splitlines() or [type(e).__name__])[0]
                load_backbone_checkpoint(self, weights, why=f"timm's loader: {reason}")

    def forward(self, x):
        return self.net(x)[-1]


def load_backbone_checkpoint(backbone: nn.Module, path, why: str = "") -> int:
    """Load a torchvision/timm state dict by path into the backbone by parameter name (classifier keys ignored):
    every tensor of the backbone must be there (BatchNorm's num_batches_tracked may be absent, as in torchvision's
    files). Returns the number of tensors loaded. `why`: the reason an earlier loader refused it, for messages."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "backbone checkpoint not found")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        sd = load_file(str(path))
    else:
        try:
            with warnings.catch_warnings():   # torch warns about foreign pickles before failing on them
                warnings.simplefilter("ignore")
                sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 -- truncated zip, pickle errors, foreign formats
            raise InputError(path, f"cannot read backbone checkpoint: not a torch state-dict file "
                                   f"({type(e).__name__})") from None
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    module = backbone.net if isinstance(backbone, TimmBackbone) else backbone
    target = module.state_dict()
    matched = {k: v for k, v in sd.items() if k in target and target[k].shape == v.shape}
    why = f" ({why})" if why else ""
    if not matched:
        raise InputError(path, f"no tensor of this checkpoint matches the backbone's parameter names{why}")
    missing = [k for k in target if k not in matched and not k.endswith("num_batches_tracked")]
    if missing:
        raise InputError(path, f"fits the backbone only in part: {len(missing)} of its {len(target)} tensors "
                               f"missing or of another shape, e.g. {missing[0]}{why}")
    module.load_state_dict(matched, strict=False)
    return len(matched)


def build_backbone(cfg: ModelConfig) -> nn.Module:
    """The backbone with its weights: model.backbone_ckpt when set, else with model.pretrained the cached
    ImageNet weights (pretrained_weights_file), else random."""
    weights = cfg.backbone_ckpt or (pretrained_weights_file(cfg.backbone) if cfg.pretrained else None)
    if cfg.backbone in ResNet.LAYERS:
        bb = ResNet(cfg.backbone)
        if weights:
            load_backbone_checkpoint(bb, weights)
        return bb
    if cfg.backbone.startswith("timm:"):
        if weights and not Path(weights).is_file():
            raise InputError(weights, "backbone checkpoint not found")
        return TimmBackbone(cfg.backbone[5:], weights)
    raise InputError(cfg.backbone, "unknown backbone (resnet18, resnet34 or timm:<name>)")


# ------------------------------------------------------------------------------------------------ heads
def conv_gn(cin, cout, stride=1):
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(min(32, cout // 4), cout), nn.GELU()]


def gdrn_init(module: nn.Module, out_layers=()) -> None:
    """GDRN's head init: convs, deconvs and linears normal(0, 0.001), GroupNorm weight 1 and bias 0, biases 0;
    `out_layers` normal(0, 0.01)."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.normal_(m.weight, 0.0, 0.001)
        elif isinstance(m, nn.GroupNorm):
            nn.init.ones_(m.weight)
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear, nn.GroupNorm)) and m.bias is not None:
            nn.init.zeros_(m.bias)
    for m in out_layers:
        nn.init.normal_(m.weight, 0.0, 0.01)


class RefractiveHead(nn.Module):
    """Stride-32 features -> `cout` maps at input / 4 (GDRNPP's TopDownMaskXyzRegionHead, up_types deconv,
    bilinear, bilinear; 2 convs per stage; one shared 1x1 output conv)."""

    def __init__(self, cin: int, ch: int, cout: int):
        super().__init__()
        layers = [nn.ConvTranspose2d(cin, ch, 3, 2, 1, output_padding=1, bias=False),
                  nn.GroupNorm(min(32, ch // 4), ch), nn.GELU(), *conv_gn(ch, ch), *conv_gn(ch, ch)]
        for _ in range(2):   # nn.UpsamplingBilinear2d = bilinear with align_corners=True
            layers += [nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
                       *conv_gn(ch, ch), *conv_gn(ch, ch)]
        self.features = nn.Sequential(*layers)
        self.out = nn.Conv2d(ch, cout, 1)
        gdrn_init(self, [self.out])

    def forward(self, f):
        return self.out(self.features(f))


class PatchPnP(nn.Module):
    def __init__(self, cin: int, map_res: int, init: str = "torch"):
        super().__init__()
        self.convs = nn.Sequential(*conv_gn(cin, 128, 2), *conv_gn(128, 128, 2), *conv_gn(128, 128, 2))
        side = -(-map_res // 8)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(128 * side * side, 1024), nn.GELU(),
                                nn.Linear(1024, 256), nn.GELU())
        self.rot = nn.Linear(256, 6)
        self.trans = nn.Linear(256, 3)
        # model.pnp_init: PyTorch's default, or GDRN's ConvPnPNet one (normal 0.001, fc_r / fc_t 0.01); docs/MODEL.md
        if init == "gdrn":
            gdrn_init(self, [self.rot, self.trans])

    def forward(self, x):
        h = self.fc(self.convs(x))
        return self.rot(h), self.trans(h)


# ------------------------------------------------------------------------------------------------ layouts
MAP_CHANNELS = {"xyz": 3, "flow": 2, "rho": 1}


def head_layout(cfg: ModelConfig) -> dict[str, int]:
    """Per-sample head outputs, in channel order: {name: channels} (a class-aware head has these per object); the
    maps are config.predicted_maps'."""
    maps = predicted_maps(cfg)
    lay = {"mask": 1, **{k: c for k, c in MAP_CHANNELS.items() if k in maps}}
    lay["regions"] = cfg.n_regions + 1   # channel 0: background
    return lay


def pnp_uses(cfg: ModelConfig, key: str) -> bool:
    """model.pnp_coord2d / model.pnp_mask resolved: `auto` follows the reference of the mode (refractive:
    ReFlow6D, mask concatenated, no 2D coordinates; geometric: GDRNPP, 2D coordinates, no mask)."""
    v = getattr(cfg, f"pnp_{key}")
    if v == "auto":
        return (cfg.mode == "geometric") == (key == "coord2d")
    return bool(v)


def pnp_layout(cfg: ModelConfig) -> list[tuple[str, int]]:
    """The Patch-PnP input, in channel order: [(name, channels)]. refractive (ReFlow6D's order): regions
    (softmax over the foreground), flow, rho, mask, coord2d; geometric (GDRNPP's): xyz, coord2d, regions, mask."""
    lay = head_layout(cfg)
    maps = [(k, lay[k]) for k in ("xyz", "flow", "rho") if k in lay]
    regions, mask, coord = ("regions", cfg.n_regions), ("mask", 1), ("coord2d", 2)
    if cfg.mode == "geometric":
        parts = [*maps, coord, regions, mask]
    else:
        parts = [regions, *maps, mask, coord]
    return [p for p in parts if p[0] not in ("mask", "coord2d") or pnp_uses(cfg, p[0])]


# ------------------------------------------------------------------------------------------------ network
class ReFlow6D(nn.Module):
    """forward(img, coord=None, obj_index=None) -> dict of maps (at input/4) and pose outputs (allocentric rot6d,
    SITE).

    n_objects: objects of the model (a class-aware head has outputs for each; checkpoints store them).
    xyz_min, xyz_size: (n_objects, 3) mm, the box that data.py normalises xyz targets with
    ((xyz - xyz_min) / xyz_size); the geometric baseline denormalises with it for Patch-PnP. Default (when not
    given; a checkpoint's state dict restores them): the 1 m cube centred on the origin.
    """

    def __init__(self, cfg: ModelConfig, input_res: int, n_objects: int = 1, xyz_min=None, xyz_size=None):
        super().__init__()
        if cfg.mode not in ("refractive", "geometric"):
            raise InputError(cfg.mode, "model.mode must be refractive or geometric")
        if input_res % BACKBONE_STRIDE:
            raise InputError(input_res, f"input_res must be a multiple of {BACKBONE_STRIDE}")
        if n_objects < 1:
            raise ValueError(f"n_objects must be >= 1, got {n_objects}")
        self.cfg, self.input_res, self.map_res = cfg, input_res, input_res // 4
        self.n_objects = n_objects
        self.n_classes = n_objects if cfg.class_aware else 1   # output sets of the head
        self.backbone = build_backbone(cfg)
        self.head_layout = head_layout(cfg)
        self.pnp_layout = pnp_layout(cfg)
        self.head = RefractiveHead(self.backbone.out_channels, cfg.head_channels,
                                   self.n_classes * sum(self.head_layout.values()))
        self.pnp = PatchPnP(sum(c for _, c in self.pnp_layout), self.map_res, cfg.pnp_init)
        for name, value, default in (("xyz_min", xyz_min, -MM_PER_M / 2), ("xyz_size", xyz_size, MM_PER_M)):
            t = (torch.full((n_objects, 3), default) if value is None
                 else torch.from_numpy(np.array(value, dtype=np.float32).reshape(-1, 3)))
            if t.shape != (n_objects, 3):
                raise ValueError(f"{name}: expected ({n_objects}, 3), got {tuple(t.shape)}")
            self.register_buffer(name, t)

    def _obj_index(self, obj_index, B: int, device, what: str):
        if obj_index is not None:
            return torch.as_tensor(obj_index, device=device).long().reshape(B)
        if self.n_objects > 1:
            raise ValueError(f"a model of {self.n_objects} objects needs obj_index for {what}")
        return torch.zeros(B, dtype=torch.long, device=device)

    def split_head(self, raw, obj_index=None) -> dict:
        """Head output (B, n_classes * sum(head_layout), h, w) -> {name: (B, c, h, w)}: each sample's own
        object's channels (blocks per name, object-major inside a block)."""
        B, _, h, w = raw.shape
        if self.n_classes > 1:
            idx = self._obj_index(obj_index, B, raw.device, "its class-aware outputs")
            rows = torch.arange(B, device=raw.device)
        out, i = {}, 0
        for name, c in self.head_layout.items():
            block = raw[:, i:i + self.n_classes * c]
            i += self.n_classes * c
            out[name] = block if self.n_classes == 1 else block.reshape(B, self.n_classes, c, h, w)[rows, idx]
        return out

    def pnp_input(self, out: dict, coord=None, obj_index=None, maps=None):
        """The Patch-PnP input from the network outputs, channels in `pnp_layout` order. `maps`: GT maps that
        replace the predicted ones (train.pnp_gt_iters): mask, flow, rho, xyz as the loader's targets, regions as
        per-pixel probabilities over the foreground regions."""
        maps = maps or {}
        parts = []
        for name, _ in self.pnp_layout:
            src = maps if name in maps else out
            if name == "regions":   # GDR-Net: softmax over the foreground channels only
                x = src["regions"] if name in maps else torch.softmax(out["regions"][:, 1:], dim=1)
            elif name == "xyz":     # GDRNPP denormalises by the extents; here back to model coordinates (m)
                k = self._obj_index(obj_index, src["xyz"].shape[0], src["xyz"].device, "the xyz denormalisation")
                lo, size = self.xyz_min[k][:, :, None, None], self.xyz_size[k][:, :, None, None]
                x = (src["xyz"] * size + lo) / MM_PER_M
            elif name == "coord2d":
                if coord is None:
                    raise ValueError("this Patch-PnP input has the crop's 2D coordinate maps (coord)")
                x = coord.to(out["mask"].dtype)
            elif name == "flow":
                x = self.pnp_flow_input(src["flow"])
            else:
                x = src[name]
            parts.append(x.detach() if self.cfg.pnp_detach else x)
        return torch.cat(parts, dim=1)

    def pnp_flow_input(self, flow):
        """The flow as Patch-PnP reads it: model.pnp_flow tanh, bounded and in fractions of the crop; raw, pixels."""
        return torch.tanh(flow / (PNP_FLOW_SCALE * self.map_res)) if self.cfg.pnp_flow == "tanh" else flow

    def forward(self, img, coord=None, obj_index=None, pnp_maps=None):
        out = self.split_head(self.head(self.backbone(img)), obj_index)
        out["mask_logit"] = out.pop("mask")
        out["mask"] = torch.sigmoid(out["mask_logit"])
        if "rho" in out:
            out["rho"] = torch.sigmoid(out["rho"])
        # flow (the data loader's units, not bounded) and xyz (normalised model coordinates, GDRNPP's L1 target)
        # are regressed unsquashed
        rot6d, site = self.pnp(self.pnp_input(out, coord, obj_index, pnp_maps))
        out["rot6d"], out["site"] = rot6d, site
        out["R_allo"] = geometry.rot6d_to_matrix(rot6d)
        return out


def gt_pnp_maps(batch: dict, n_regions: int) -> dict:
    """The loader's GT maps as Patch-PnP inputs (ReFlow6D.pnp_input's `maps`): regions one-hot over the
    foreground (label 0 is background)."""
    regions = F.one_hot(batch["regions"].long(), n_regions + 1)[..., 1:].permute(0, 3, 1, 2).float()
    return {"mask": batch["mask"], "flow": batch["flow"], "rho": batch["rho"], "xyz": batch["xyz"],
            "regions": regions}


# ------------------------------------------------------------------------------------------------ inference
class PoseOutputs(nn.Module):
    """The network with the outputs named by `keys` as a tuple, for exporters that need fixed outputs (ONNX)."""

    def __init__(self, net: nn.Module, keys):
        super().__init__()
        self.net, self.keys = net, tuple(keys)

    def forward(self, img, coord, obj_index):
        out = self.net(img, coord, obj_index)
        return tuple(out[k] for k in self.keys)


def decode_pose(out: dict, K, center, box_wh, side, map_res: int, t_unit: float):
    """Network outputs -> egocentric R (B,3,3) and t (B,3) in mm (t_unit: mm per SITE length unit)."""
    t = geometry.site_decode(out["site"], K, center, box_wh, side, map_res) * t_unit
    return geometry.allo_to_ego(out["R_allo"], t), t
