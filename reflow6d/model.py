"""ReFlow6D network: backbone -> refractive head (mask, flow, rho, regions) -> Patch-PnP (rot6d, SITE).

Numbers from GDR-Net / GDRNPP (../shared/REFERENCE.md): head = deconv k3 s2 then two bilinear x2 stages with
2 conv3x3 + GroupNorm(32) + activation each; output map = input / 4. Patch-PnP = 3 x (conv3x3 s2, 128, GN, act),
FC 1024, FC 256, rot6d (6) + SITE (3). Geometric baseline (GDR-Net): xyz coordinate maps instead of flow and rho.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from matting_render.errors import InputError

from . import geometry
from .config import ModelConfig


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


class TimmBackbone(nn.Module):
    def __init__(self, name: str):
        super().__init__()
        import timm

        self.net = timm.create_model(name, pretrained=False, features_only=True, out_indices=(-1,))
        self.out_channels = self.net.feature_info.channels()[-1]

    def forward(self, x):
        return self.net(x)[-1]


def load_backbone_checkpoint(backbone: nn.Module, path) -> int:
    """Load a torchvision/timm state dict by path (classifier keys ignored). Returns the number of tensors loaded."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "backbone checkpoint not found")
    sd = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    target = backbone.net.state_dict() if isinstance(backbone, TimmBackbone) else backbone.state_dict()
    matched = {k: v for k, v in sd.items() if k in target and target[k].shape == v.shape}
    if not matched:
        raise InputError(path, "no tensor of this checkpoint matches the backbone's parameter names")
    (backbone.net if isinstance(backbone, TimmBackbone) else backbone).load_state_dict(matched, strict=False)
    return len(matched)


def build_backbone(cfg: ModelConfig) -> nn.Module:
    if cfg.backbone in ResNet.LAYERS:
        bb = ResNet(cfg.backbone)
    elif cfg.backbone.startswith("timm:"):
        try:
            bb = TimmBackbone(cfg.backbone[5:])
        except ImportError:
            raise InputError(cfg.backbone, "timm backbones need `pip install timm` (without torch deps)") from None
    else:
        raise InputError(cfg.backbone, "unknown backbone (resnet18, resnet34 or timm:<name>)")
    if cfg.backbone_ckpt:
        load_backbone_checkpoint(bb, cfg.backbone_ckpt)
    return bb


# ------------------------------------------------------------------------------------------------ heads
def conv_gn(cin, cout, stride=1):
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(min(32, cout // 4), cout), nn.GELU()]


class RefractiveHead(nn.Module):
    """Stride-32 features -> maps at input / 4: deconv x2, then two (bilinear x2, 2 x conv-GN-GELU)."""

    def __init__(self, cin: int, ch: int, cout: int):
        super().__init__()
        self.deconv = nn.Sequential(nn.ConvTranspose2d(cin, ch, 3, 2, 1, output_padding=1, bias=False),
                                    nn.GroupNorm(min(32, ch // 4), ch), nn.GELU())
        self.up1 = nn.Sequential(*conv_gn(ch, ch), *conv_gn(ch, ch))
        self.up2 = nn.Sequential(*conv_gn(ch, ch), *conv_gn(ch, ch))
        self.out = nn.Conv2d(ch, cout, 1)

    def forward(self, f):
        x = self.deconv(f)
        x = self.up1(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))
        x = self.up2(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))
        return self.out(x)


class PatchPnP(nn.Module):
    def __init__(self, cin: int, map_res: int):
        super().__init__()
        self.convs = nn.Sequential(*conv_gn(cin, 128, 2), *conv_gn(128, 128, 2), *conv_gn(128, 128, 2))
        side = -(-map_res // 8)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(128 * side * side, 1024), nn.GELU(),
                                nn.Linear(1024, 256), nn.GELU())
        self.rot = nn.Linear(256, 6)
        self.trans = nn.Linear(256, 3)

    def forward(self, x):
        h = self.fc(self.convs(x))
        return self.rot(h), self.trans(h)


class ReFlow6D(nn.Module):
    """forward(img, coord=None) -> dict of maps (at input/4) and pose outputs (allocentric rot6d, SITE)."""

    def __init__(self, cfg: ModelConfig, input_res: int):
        super().__init__()
        if cfg.mode not in ("refractive", "geometric"):
            raise InputError(cfg.mode, "model.mode must be refractive or geometric")
        if input_res % 32:
            raise InputError(input_res, "input_res must be a multiple of 32")
        self.cfg, self.input_res, self.map_res = cfg, input_res, input_res // 4
        self.backbone = build_backbone(cfg)
        self.layout = self.channel_layout(cfg)
        self.head = RefractiveHead(self.backbone.out_channels, cfg.head_channels, sum(self.layout.values()))
        pnp_in = cfg.n_regions + sum(v for k, v in self.layout.items() if k != "regions")
        self.pnp = PatchPnP(pnp_in + (2 if cfg.pnp_coord2d else 0), self.map_res)

    @staticmethod
    def channel_layout(cfg: ModelConfig) -> dict[str, int]:
        lay = {"mask": 1}
        if cfg.mode == "geometric":
            lay["xyz"] = 3
        else:
            if cfg.use_flow:
                lay["flow"] = 2
            if cfg.use_rho:
                lay["rho"] = 1
        lay["regions"] = cfg.n_regions + 1
        return lay

    def forward(self, img, coord=None):
        raw = self.head(self.backbone(img))
        out, parts, i = {}, [], 0
        for name, c in self.layout.items():
            out[name] = raw[:, i:i + c]
            i += c
        out["mask_logit"] = out.pop("mask")
        out["mask"] = torch.sigmoid(out["mask_logit"])
        if "rho" in out:
            out["rho"] = torch.sigmoid(out["rho"])
        if "xyz" in out:
            out["xyz"] = torch.sigmoid(out["xyz"])
        # flow is regressed in units of the map side (flow_px / map_res); no squashing: it can exceed 1
        region_prob = torch.softmax(out["regions"], dim=1)[:, 1:]
        parts = [region_prob] + [out[k] for k in ("xyz", "flow", "rho") if k in out] + [out["mask"]]
        if self.cfg.pnp_coord2d:
            if coord is None:
                raise ValueError("pnp_coord2d needs the crop's coordinate maps")
            parts.append(coord)
        rot6d, site = self.pnp(torch.cat(parts, dim=1))
        out["rot6d"], out["site"] = rot6d, site
        out["R_allo"] = geometry.rot6d_to_matrix(rot6d)
        return out


def decode_pose(out: dict, K, center, box_wh, side, map_res: int, t_unit: float):
    """Network outputs -> egocentric R (B,3,3) and t (B,3) in mm (t_unit: mm per SITE length unit)."""
    t = geometry.site_decode(out["site"], K, center, box_wh, side, map_res) * t_unit
    return geometry.allo_to_ego(out["R_allo"], t), t
