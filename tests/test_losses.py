"""Losses: the compositing loss is differentiable, reaches flow and rho and ignores invalid pixels; each ablation
removes exactly its terms; the rotation loss is GDRNPP's point matching in metres, symmetry-aware."""
import dataclasses

import numpy as np
import pytest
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
            "obj_index": torch.zeros(B, dtype=torch.long), "coord": torch.zeros(B, 2, n, n),
            "K": torch.tensor([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]]).expand(B, 3, 3),
            "center": torch.tensor([[80.0, 60.0]]).expand(B, 2), "box_wh": torch.tensor([[40.0, 40.0]]).expand(B, 2),
            "side": torch.full((B,), 60.0)}


def _ctx():
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 20
    return PoseLossContext([_Model(pts, {"diameter": 100.0})], 0.01)


def _only_composite(no_composite):
    zero = {f.name: 0.0 for f in dataclasses.fields(LossConfig)
            if f.type == "float" and f.name != "max_sym_disc_step"}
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


def test_compositing_loss_gradient_is_zero_at_invalid_pixels():
    """Where the GT matte is invalid (total internal reflection: flow 0 by convention), L_comp must not pull the
    predicted flow anywhere; at valid pixels it must."""
    torch.manual_seed(1)
    b = _batch(B=1, n=16)
    invalid = torch.zeros_like(b["mask"])
    invalid[..., 6:9, 4:12] = 1.0
    b["valid"] = b["mask"] * (1 - invalid)
    flow = (b["flow"] + 0.3 * torch.randn_like(b["flow"])).requires_grad_(True)
    out = {"mask": b["mask"], "flow": flow, "rho": b["rho"], "regions": torch.zeros(1, 65, 16, 16),
           "R_allo": torch.eye(3)[None], "site": torch.zeros(1, 3)}
    compute_losses(out, b, _only_composite(False), _ctx(), 1000.0)["composite"].backward()
    g = flow.grad.abs().sum(1, keepdim=True)
    assert (invalid * b["mask"]).sum() > 0 and g[(invalid * b["mask"]) > 0].max() == 0
    assert (g[b["valid"] > 0] > 0).float().mean() > 0.9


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
    ctx_sym = PoseLossContext([_Model(pts, sym_info)], 0.01)
    ctx_plain = PoseLossContext([_Model(pts, {"diameter": 100.0})], 0.01)
    R_gt = torch.eye(3)[None]
    idx = torch.zeros(1, dtype=torch.long)
    # any spin about the axis is within half a sampling step (2 pi / 315 rad) of a sampled symmetry
    for deg in (30.0, 77.7, 181.3):
        R_pred = torch.tensor(rotation_about([0, 0, 1], np.radians(deg)), dtype=torch.float32)[None]
        assert float(_point_matching(R_pred, R_gt, idx, ctx_sym)) < 6e-4
        assert float(_point_matching(R_pred, R_gt, idx, ctx_plain)) > 0.005
    assert float(_point_matching(R_gt, R_gt, idx, ctx_plain)) == 0.0


def test_point_matching_equals_pypmloss():
    """PyPMLoss (GDRNPP core/gdrn_modeling/losses/pm_loss.py, L1, rotation only) is 3 x the mean of |R_pred X -
    R_gt X| over points and coordinates, X in metres. A half turn about z against the identity moves (x, y) to
    (-x, -y): 3 x mean over points of (2|x| + 2|y| + 0) / 3 = mean(2|x| + 2|y|); and a quarter turn about x
    against a quarter turn about y, written out per coordinate."""
    pts = np.random.default_rng(2).normal(size=(500, 3)) * 30       # mm
    ctx = PoseLossContext([_Model(pts, {"diameter": 100.0})], 0.01)
    idx = torch.zeros(1, dtype=torch.long)
    R_pred = torch.tensor(rotation_about([0, 0, 1], np.pi), dtype=torch.float32)[None]
    got = float(_point_matching(R_pred, torch.eye(3)[None], idx, ctx))
    expect = float(np.mean(2 * np.abs(pts[:, 0]) + 2 * np.abs(pts[:, 1])) / 1000.0)
    assert abs(got - expect) < 1e-6
    Rx, Ry = rotation_about([1, 0, 0], np.pi / 2), rotation_about([0, 1, 0], np.pi / 2)
    got = float(_point_matching(torch.tensor(Rx, dtype=torch.float32)[None],
                                torch.tensor(Ry, dtype=torch.float32)[None], idx, ctx))
    m = pts / 1000.0
    expect = 3 * float(np.mean(np.abs(m @ Rx.T - m @ Ry.T)))
    assert abs(got - expect) < 1e-6 and got > 0.01


ABLATION_TERMS = {   # ReFlow6D's table 3: each switch removes its map and every loss that uses it
    (): {"mask", "flow", "rho", "region", "rot", "centroid", "z", "composite"},
    ("no_composite",): {"mask", "flow", "rho", "region", "rot", "centroid", "z"},
    ("no_flow",): {"mask", "rho", "region", "rot", "centroid", "z"},
    ("no_rho",): {"mask", "flow", "region", "rot", "centroid", "z"},
    ("geometric",): {"mask", "xyz", "region", "rot", "centroid", "z"},
}


@pytest.mark.parametrize("ablation", list(ABLATION_TERMS), ids=lambda a: "+".join(a) or "full")
def test_each_ablation_removes_exactly_its_loss_terms(ablation):
    from reflow6d.config import Config, active_loss_terms, apply_ablations

    cfg = apply_ablations(Config(), ablation)
    cfg.model.head_channels = 32
    net = ReFlow6D(cfg.model, 64)
    b = _batch(B=2, n=16)
    out = net(torch.randn(2, 3, 64, 64), b["coord"])
    terms = compute_losses(out, b, cfg.loss, _ctx(), 1000.0)
    assert set(terms) - {"total"} == ABLATION_TERMS[ablation] == set(active_loss_terms(cfg))


def test_flow_unit_map_is_the_pixel_term_over_the_map_side():
    torch.manual_seed(0)
    net = ReFlow6D(ModelConfig(head_channels=32), 64)
    b = _batch(B=2, n=16)
    out = net(torch.randn(2, 3, 64, 64))
    assert LossConfig().flow_unit == "map"          # the default since the learner-recipe study
    px = compute_losses(out, b, dataclasses.replace(LossConfig(), flow_unit="px"), _ctx(), 1000.0)["flow"]
    per_map = compute_losses(out, b, LossConfig(), _ctx(), 1000.0)["flow"]
    assert float(px) > 0 and abs(float(per_map) * 16 - float(px)) < 1e-6 * float(px) + 1e-9
