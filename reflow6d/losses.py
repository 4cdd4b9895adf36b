"""ReFlow6D losses: maps (mask, flow, rho, regions or xyz), pose (point matching, centroid, z) and the
differentiable compositing loss. All weights come from LossConfig (configs/train/reflow6d.yaml `loss:`)."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .composite import composite_torch
from .config import LossConfig, loss_term_applies
from .geometry import rotation_angle_deg


def _masked_l1(pred, gt, m):
    """GDRNPP's map loss: sum of |pred - gt| over channels and the pixels where m > 0, over the pixel count."""
    return (torch.abs(pred - gt) * m).sum() / m.sum().clamp_min(1.0)


class PoseLossContext:
    """Per-object constants the rotation loss needs: model points in metres (GDRNPP's PyPMLoss) and the rotations
    of the symmetry set (continuous symmetries sampled as GDR-Net's sym_infos, max_sym_disc_step)."""

    def __init__(self, models: list, max_sym_disc_step: float, device="cpu"):
        """`models`: one per object index, with .points (mm) and .info (reflow6d.data.ObjectModel)."""
        from .metrics import symmetry_transformations

        self.points = torch.stack([torch.as_tensor(m.points / POINTS_UNIT, dtype=torch.float32)
                                   for m in models]).to(device)
        self.syms = [torch.as_tensor(np.stack([s["R"] for s in symmetry_transformations(m, max_sym_disc_step)]),
                                     dtype=torch.float32).to(device) for m in models]


POINTS_UNIT = 1000.0      # model points mm -> m in the rotation loss


PM_COORDS = 3            # PyPMLoss returns 3 * the mean: "3 is for mean reduction on the point dim"


def _point_matching(R_pred, R_gt, obj_index, ctx: PoseLossContext):
    """PyPMLoss (L1, rotation only): 3 x mean |R_pred X - R_gt S X| over points and coordinates (metres), i.e. the
    per-point L1 distance summed over x, y, z and averaged over points, with the symmetric GT rotation S that fits
    R_pred best."""
    losses = []
    for b in range(R_pred.shape[0]):
        k = int(obj_index[b])
        pts, syms = ctx.points[k], ctx.syms[k]               # (P,3), (S,3,3)
        pred = pts @ R_pred[b].T                             # (P,3)
        gts = torch.einsum("sij,pj->spi", R_gt[b] @ syms, pts)  # (S,P,3)
        losses.append(torch.abs(gts - pred[None]).mean((-1, -2)).min())
    return PM_COORDS * torch.stack(losses).mean()


def predicted_pose(out: dict, batch: dict, t_unit: float):
    """Egocentric rotation and translation (mm) from the network's allocentric rot6d and SITE, as at test time
    (GDRNPP's pose_from_pred_centroid_z: allocentric -> egocentric with the predicted translation)."""
    from .model import decode_pose

    return decode_pose(out, batch["K"], batch["center"], batch["box_wh"], batch["side"], batch["mask"].shape[-1],
                       t_unit)


def compute_losses(out: dict, batch: dict, cfg: LossConfig, ctx: PoseLossContext, t_unit: float):
    """Weighted loss terms (dict of scalars; 'total' is their sum). A term is present when its weight is not 0
    and the model predicts what it needs: an ablated map takes every loss that uses it along (ReFlow6D's table 3).
    Flow and the composite are judged where the GT matte is valid (mask & valid): elsewhere the GT flow is 0 by
    convention, not a measurement."""
    terms = {}
    m, valid = batch["mask"], batch["valid"]

    maps = {k for k in ("flow", "rho", "xyz") if k in out}

    def add(name, weight, fn):
        if weight and loss_term_applies(name, maps, cfg):
            terms[name] = weight * fn()

    add("mask", cfg.mask, lambda: torch.abs(out["mask"] - m).mean())
    # flow_unit map: the L1 in fractions of the map side, as the code before issue 11 (scale-free: the same
    # term at every input size; in pixels the term is map_res times larger and takes most of the gradient)
    per = float(m.shape[-1]) if cfg.flow_unit == "map" else 1.0
    add("flow", cfg.flow, lambda: _masked_l1(out["flow"], batch["flow"], valid) / per)
    add("rho", cfg.rho, lambda: _masked_l1(out["rho"], batch["rho"], m))
    add("xyz", cfg.xyz, lambda: _masked_l1(out["xyz"], batch["xyz"], batch["xyz_valid"]))
    has_lab = batch["xyz_valid"][:, 0] > 0

    def region():
        ce = F.cross_entropy(out["regions"], batch["regions"], reduction="none")
        return (ce * has_lab).sum() / has_lab.sum().clamp_min(1)

    add("region", cfg.region, region)
    R_pred, _ = predicted_pose(out, batch, t_unit)
    add("rot", cfg.rot, lambda: _point_matching(R_pred, batch["R"], batch["obj_index"], ctx))
    add("centroid", cfg.centroid, lambda: torch.abs(out["site"][:, :2] - batch["site"][:, :2]).mean())
    add("z", cfg.z, lambda: torch.abs(out["site"][:, 2] - batch["site"][:, 2]).mean())

    def comp():
        c_pred = composite_torch(batch["bg"], out["flow"], out["rho"], out["mask"])
        c_gt = composite_torch(batch["bg"], batch["flow"], batch["rho"], m)
        return _masked_l1(c_pred, c_gt, valid)

    add("composite", cfg.composite, comp)
    terms["total"] = sum(terms.values()) if terms else torch.zeros((), device=m.device)
    return terms


def rotation_errors_deg(R_pred, R_gt, obj_index, ctx: PoseLossContext) -> np.ndarray:
    """Per sample: smallest rotation angle between R_pred and any symmetric version of R_gt (degrees)."""
    out = []
    for b in range(R_pred.shape[0]):
        gts = (R_gt[b] @ ctx.syms[int(obj_index[b])]).detach().double()
        out.append(float(rotation_angle_deg(R_pred[b].detach().double()[None], gts).min()))
    return np.asarray(out)
