"""Losses: the compositing loss is differentiable and reaches flow and rho; symmetry-aware point matching."""
import dataclasses

import numpy as np
import torch

from matting_render.geometry import rotation_about
from reflow6d.losses import LossConfig, PoseLossContext, _point_matching, compute_losses
from reflow6d.model import ModelConfig, ReFlow6D


class _Model:  # the two fields PoseLossContext reads from data.ObjectModel
    def __init__(self, points, info):
        self.points, self.info = points, info


def _batch(B=2, n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    mask = ((yy - n / 2).abs() < n / 4) & ((xx - n / 2).abs() < n / 3)
    mask = mask.float()[None, None].expand(B, 1, n, n).contiguous()
    return {"mask": mask, "valid": mask, "flow": 0.1 * torch.randn(B, 2, n, n, generator=g) * mask,
            "rho": 0.5 + 0.3 * torch.rand(B, 1, n, n, generator=g), "bg": torch.rand(B, 3, n, n, generator=g),
            "xyz": torch.rand(B, 3, n, n, generator=g), "xyz_valid": mask,
            "regions": (mask[:, 0] * 5).long(), "R": torch.eye(3).expand(B, 3, 3),
            "t": torch.tensor([[0.0, 0.0, 500.0]]).expand(B, 3), "site": torch.zeros(B, 3),
            "obj_index": torch.zeros(B, dtype=torch.long), "coord": torch.zeros(B, 2, n, n)}


def _ctx():
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 20
    return PoseLossContext([_Model(pts, {"diameter": 100.0})], 10.0)


def _only_composite(no_composite):
    zero = {f.name: 0.0 for f in dataclasses.fields(LossConfig) if f.type == "float" and f.name != "sym_step_deg"}
    zero["composite"] = 1.0
    return dataclasses.replace(LossConfig(), **zero, no_composite=no_composite)


def test_compositing_loss_alone_reaches_flow_rho_and_the_network():
    torch.manual_seed(0)
    net = ReFlow6D(ModelConfig(head_channels=32), 64)
    batch = _batch(B=2, n=16)
    out = net(torch.randn(2, 3, 64, 64))
    for k in ("flow", "rho"):
        out[k].retain_grad()
    terms = compute_losses(out, batch, _only_composite(False), _ctx(), 1000.0)
    assert set(terms) == {"composite", "total"} and terms["total"] > 0
    terms["total"].backward()
    assert out["flow"].grad.abs().sum() > 0 and out["rho"].grad.abs().sum() > 0
    assert net.head.out.weight.grad.abs().sum() > 0
    # the gradient of the flow is confined to the GT mask (L1 inside the mask)
    assert out["flow"].grad[batch["mask"].expand(-1, 2, -1, -1) == 0].abs().max() == 0


def test_no_composite_switch_removes_the_gradient():
    net = ReFlow6D(ModelConfig(head_channels=32), 64)
    out = net(torch.randn(2, 3, 64, 64))
    terms = compute_losses(out, _batch(), _only_composite(True), _ctx(), 1000.0)
    assert "composite" not in terms and not terms["total"].requires_grad and float(terms["total"]) == 0.0


def test_composite_loss_is_zero_for_the_gt_matte_and_drives_flow_toward_it():
    b = _batch(B=1, n=16)
    cfg, ctx = _only_composite(False), _ctx()
    gt_out = {"mask": b["mask"], "flow": b["flow"], "rho": b["rho"], "regions": torch.zeros(1, 65, 16, 16),
              "R_allo": torch.eye(3)[None], "site": torch.zeros(1, 3)}
    assert float(compute_losses(gt_out, b, cfg, ctx, 1000.0)["composite"]) == 0.0
    flow = torch.zeros_like(b["flow"], requires_grad=True)
    opt = torch.optim.Adam([flow], lr=0.01)
    losses = []
    for _ in range(60):
        loss = compute_losses(dict(gt_out, flow=flow), b, cfg, ctx, 1000.0)["composite"]
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert losses[0] > 0.01 and losses[-1] < 0.6 * losses[0]


def test_point_matching_is_symmetry_aware():
    pts = np.random.default_rng(1).normal(size=(300, 3)) * 20
    sym_info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    ctx_sym = PoseLossContext([_Model(pts, sym_info)], 10.0)
    ctx_plain = PoseLossContext([_Model(pts, {"diameter": 100.0})], 10.0)
    R_gt = torch.eye(3)[None]
    R_pred = torch.tensor(rotation_about([0, 0, 1], np.radians(30)), dtype=torch.float32)[None]
    idx = torch.zeros(1, dtype=torch.long)
    assert float(_point_matching(R_pred, R_gt, idx, ctx_sym)) < 1e-5  # 30 deg is one of the sampled symmetries
    assert float(_point_matching(R_pred, R_gt, idx, ctx_plain)) > 0.05
    assert float(_point_matching(R_gt, R_gt, idx, ctx_plain)) == 0.0
