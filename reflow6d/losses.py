"""ReFlow6D losses: maps (mask, flow, rho, regions or xyz), pose (point matching, centroid, z) and the
differentiable compositing loss. All weights come from LossConfig (configs/reflow6d.yaml `loss:`)."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from matting_render.geometry import rotation_angle_deg

from . import geometry
from .config import LossConfig


def _masked_l1(pred, gt, m):
    """Mean |pred - gt| over the pixels where m > 0 (m broadcast over channels)."""
    m = m.expand_as(pred)
    return (torch.abs(pred - gt) * m).sum() / m.sum().clamp_min(1.0)


def composite_torch(background, flow, rho, mask):
    """matting_render.composite.composite in torch, differentiable (bilinear grid_sample, border replicated),
    same argument order and units: background (B,3,h,w), flow (B,2,h,w) in pixels of these maps, rho and mask
    (B,1,h,w). C = (1 - m) B + m rho B(p + flow)."""
    _, _, h, w = background.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=background.dtype, device=background.device),
                            torch.arange(w, dtype=background.dtype, device=background.device), indexing="ij")
    # align_corners=False: pixel u maps to (2u + 1) / w - 1
    look_at = torch.stack([xs, ys])[None] + flow
    grid = torch.stack([(2 * look_at[:, 0] + 1) / w - 1, (2 * look_at[:, 1] + 1) / h - 1], dim=-1)
    look = F.grid_sample(background, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return (1 - mask) * background + mask * rho * look


class PoseLossContext:
    """Per-object constants the rotation loss needs: model points (scaled by the diameter) and symmetries."""

    def __init__(self, models: list, sym_step_deg: float, device="cpu"):
        self.points = torch.stack([torch.as_tensor(m.points / m.info["diameter"], dtype=torch.float32)
                                   for m in models]).to(device)
        self.syms = [torch.as_tensor(geometry.symmetry_rotations(m.info, sym_step_deg), dtype=torch.float32)
                     .to(device) for m in models]


def _point_matching(R_pred, R_gt, obj_index, ctx: PoseLossContext):
    """Mean L1 distance of model points (in diameters) under R_pred and the symmetric GT closest to R_pred."""
    losses = []
    for b in range(R_pred.shape[0]):
        k = int(obj_index[b])
        pts, syms = ctx.points[k], ctx.syms[k]               # (P,3), (S,3,3)
        pred = pts @ R_pred[b].T                             # (P,3)
        gts = torch.einsum("sij,pj->spi", R_gt[b] @ syms, pts)  # (S,P,3)
        err = torch.abs(gts - pred[None]).sum(-1).mean(-1)   # (S,)
        losses.append(err.min())
    return torch.stack(losses).mean()


def compute_losses(out: dict, batch: dict, cfg: LossConfig, ctx: PoseLossContext, t_unit: float):
    """Weighted loss terms (dict of scalars; 'total' is their sum). Terms whose weight is 0 are left out."""
    terms = {}
    m, valid = batch["mask"], batch["valid"]

    def add(name, weight, fn):
        if weight:
            terms[name] = weight * fn()

    add("mask", cfg.mask, lambda: torch.abs(out["mask"] - m).mean())
    if "flow" in out:
        add("flow", cfg.flow, lambda: _masked_l1(out["flow"], batch["flow"], valid))
    if "rho" in out:
        add("rho", cfg.rho, lambda: _masked_l1(out["rho"], batch["rho"], m))
    if "xyz" in out:
        add("xyz", cfg.xyz, lambda: _masked_l1(out["xyz"], batch["xyz"], batch["xyz_valid"]))
    has_lab = batch["xyz_valid"][:, 0] > 0

    def region():
        ce = F.cross_entropy(out["regions"], batch["regions"], reduction="none")
        return (ce * has_lab).sum() / has_lab.sum().clamp_min(1)

    add("region", cfg.region, region)
    # rotation: allocentric -> egocentric with the GT translation (only its direction matters); test time uses
    # the predicted one
    R_pred = geometry.allo_to_ego(out["R_allo"], batch["t"] / t_unit)
    add("rot", cfg.rot, lambda: _point_matching(R_pred, batch["R"], batch["obj_index"], ctx))
    add("centroid", cfg.centroid, lambda: torch.abs(out["site"][:, :2] - batch["site"][:, :2]).mean())
    add("z", cfg.z, lambda: torch.abs(out["site"][:, 2] - batch["site"][:, 2]).mean())
    if not cfg.no_composite and ("flow" in out or "rho" in out):
        def comp():
            ones, zeros = torch.ones_like(m), torch.zeros_like(batch["flow"])
            side = batch["bg"].shape[-1]          # flow is regressed in map-side units
            c_pred = composite_torch(batch["bg"], out.get("flow", zeros) * side, out.get("rho", ones), out["mask"])
            c_gt = composite_torch(batch["bg"], batch["flow"] * side, batch["rho"], m)
            return _masked_l1(c_pred, c_gt, m)

        add("composite", cfg.composite, comp)
    terms["total"] = sum(terms.values()) if terms else torch.zeros((), device=m.device)
    return terms


def rotation_errors_deg(R_pred, R_gt, obj_index, ctx: PoseLossContext) -> np.ndarray:
    """Per sample: smallest rotation angle between R_pred and any symmetric version of R_gt (degrees)."""
    out = []
    for b in range(R_pred.shape[0]):
        gts = (R_gt[b] @ ctx.syms[int(obj_index[b])]).detach().cpu().numpy()
        out.append(rotation_angle_deg(R_pred[b].detach().cpu().numpy()[None], gts).min())
    return np.asarray(out)
