"""The ReFlow6D network (reflow6d.model): GDRNPP's head (6 convs after the deconv, bilinear align_corners=True, GDRN
init), class-aware outputs selected per sample, Patch-PnP input (foreground region softmax, layouts of every
ablation), the geometric baseline (unsquashed xyz, denormalised by the object's box, 2D coordinates), timm
backbones for real (random init, stride / channels, cached ImageNet weights, the missing-weights error) and the
input normalisation each backbone expects."""
import dataclasses

import pytest
import torch
import torch.nn as nn

from matting_render.errors import InputError
from reflow6d.config import ModelConfig, config_from_dict
from reflow6d.model import (
    HEAD_CONVS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    ReFlow6D,
    TimmBackbone,
    head_layout,
    import_timm,
    input_normalisation,
    pnp_layout,
)

RES, MAP = 64, 16


def _cfg(**kw) -> ModelConfig:
    return dataclasses.replace(ModelConfig(head_channels=32), **kw)


def _net(n_objects=1, seed=0, **kw) -> ReFlow6D:
    torch.manual_seed(seed)
    return ReFlow6D(_cfg(**kw), RES, n_objects=n_objects).eval()


def _inputs(B=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 3, RES, RES, generator=g), torch.rand(B, 2, MAP, MAP, generator=g)


# ------------------------------------------------------------------------------------------------ head
def test_head_is_gdrnpp_top_down_head_with_gdrn_init():
    net = ReFlow6D(ModelConfig(), 256)   # the paper's widths: 256 channels, GroupNorm 32
    feats = list(net.head.features)
    convs = [m for m in feats if isinstance(m, nn.Conv2d)]
    assert isinstance(feats[0], nn.ConvTranspose2d) and feats[0].kernel_size == (3, 3) and feats[0].stride == (2, 2)
    assert len(convs) == HEAD_CONVS == 6 and all(c.kernel_size == (3, 3) and c.bias is None for c in convs)
    ups = [i for i, m in enumerate(feats) if isinstance(m, nn.Upsample)]
    assert len(ups) == 2 and all(feats[i].mode == "bilinear" and feats[i].align_corners for i in ups)
    # 2 convs before the first upsampling, 2 after each
    assert [sum(isinstance(m, nn.Conv2d) for m in feats[a:b]) for a, b in zip([0, *ups], [*ups, len(feats)])] \
        == [2, 2, 2]
    gns = [m for m in feats if isinstance(m, nn.GroupNorm)]
    assert len(gns) == 7 and all(g.num_groups == 32 and g.num_channels == 256 for g in gns)
    assert all(torch.equal(g.weight, torch.ones(256)) and torch.equal(g.bias, torch.zeros(256)) for g in gns)
    assert sum(isinstance(m, nn.GELU) for m in feats) == 7
    std = lambda m: float(m.weight.detach().std())  # noqa: E731
    for m in [feats[0], *convs]:
        assert abs(std(m) - 0.001) < 5e-5 and abs(float(m.weight.detach().mean())) < 5e-5
    out = net.head.out
    assert out.kernel_size == (1, 1) and abs(std(out) - 0.01) < 1e-3
    assert torch.equal(out.bias, torch.zeros_like(out.bias))
    assert out.out_channels == 1 + 2 + 1 + 65
    # Patch-PnP keeps PyTorch's default init (GDRN's stalled the overfit run: docs/MODEL.md)
    assert std(net.pnp.fc[1]) > 0.003


def test_upsampling_is_upsamplingbilinear2d():
    x = torch.randn(1, 4, 5, 5)
    up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True)
    assert torch.allclose(up(x), nn.UpsamplingBilinear2d(scale_factor=2)(x))


def test_output_shapes_and_pose_outputs():
    net = _net()
    img, coord = _inputs()
    out = net(img, coord)
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "mask_logit": (2, 1, MAP, MAP), "mask": (2, 1, MAP, MAP), "flow": (2, 2, MAP, MAP), "rho": (2, 1, MAP, MAP),
        "regions": (2, 65, MAP, MAP), "rot6d": (2, 6), "site": (2, 3), "R_allo": (2, 3, 3)}
    assert torch.allclose(out["mask"], torch.sigmoid(out["mask_logit"]))
    assert ((out["rho"] > 0) & (out["rho"] < 1)).all()
    R = out["R_allo"]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5)


# ------------------------------------------------------------------------------------------------ class-aware
def test_class_aware_selects_each_samples_own_channels():
    net = _net(n_objects=2)
    per = sum(net.head_layout.values())
    assert net.n_classes == 2 and net.head.out.out_channels == 2 * per
    img, coord = _inputs()
    img = img[:1].expand(2, -1, -1, -1)          # the same crop twice: only the object differs
    coord = coord[:1].expand(2, -1, -1, -1)
    with torch.no_grad():
        raw = net.head(net.backbone(img))
        a = net(img, coord, torch.tensor([0, 1]))
        b = net(img, coord, torch.tensor([1, 0]))
    # the head's blocks: per name n_classes x channels, object-major
    i = 0
    for name, c in net.head_layout.items():
        key = "mask_logit" if name == "mask" else name
        own = [raw[0, i + k * c:i + (k + 1) * c] for k in range(2)]
        if name == "rho":
            own = [torch.sigmoid(o) for o in own]
        assert torch.allclose(a[key][0], own[0]) and torch.allclose(a[key][1], own[1]), name
        assert torch.allclose(b[key][0], own[1]) and torch.allclose(b[key][1], own[0]), name
        assert not torch.allclose(own[0], own[1]), name     # the test would see a swap
        i += 2 * c
    assert not torch.allclose(a["rot6d"][0], a["rot6d"][1])
    assert torch.allclose(a["rot6d"], b["rot6d"].flip(0), atol=1e-6)


def test_class_aware_selection_by_construction():
    """Synthetic head output whose every channel says which object it belongs to."""
    net = _net(n_objects=3)
    per = sum(net.head_layout.values())
    raw = torch.zeros(4, 3 * per, 2, 2)
    i = 0
    for c in net.head_layout.values():
        for k in range(3):
            raw[:, i + k * c:i + (k + 1) * c] = k + 1
        i += 3 * c
    idx = torch.tensor([2, 0, 1, 2])
    for name, maps in net.split_head(raw, idx).items():
        assert torch.equal(maps[:, 0, 0, 0], (idx + 1).float()), name
    with pytest.raises(ValueError, match="needs obj_index"):
        net.split_head(raw)


def test_one_object_class_aware_is_the_class_agnostic_network():
    aware, agnostic = _net(seed=3), _net(seed=3, class_aware=False)
    sa, sb = aware.state_dict(), agnostic.state_dict()
    assert {k: v.shape for k, v in sa.items()} == {k: v.shape for k, v in sb.items()}
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    img, coord = _inputs()
    with torch.no_grad():
        oa, ob = aware(img, coord), agnostic(img, coord, torch.zeros(2, dtype=torch.long))
    assert all(torch.equal(oa[k], ob[k]) for k in oa)


def test_class_agnostic_model_of_several_objects_has_one_output_set():
    net = _net(n_objects=3, class_aware=False)
    assert net.n_classes == 1 and net.head.out.out_channels == sum(net.head_layout.values())
    img, coord = _inputs()
    with torch.no_grad():
        a, b = net(img, coord, torch.tensor([0, 1])), net(img, coord, torch.tensor([2, 2]))
    assert torch.equal(a["flow"], b["flow"]) and torch.equal(a["rot6d"], b["rot6d"])


# ------------------------------------------------------------------------------------------------ Patch-PnP input
def test_region_softmax_is_over_the_foreground_channels_only():
    net = _net()
    regions = torch.randn(2, 65, MAP, MAP)
    out = {"regions": regions, "flow": torch.zeros(2, 2, MAP, MAP), "rho": torch.zeros(2, 1, MAP, MAP),
           "mask": torch.zeros(2, 1, MAP, MAP)}
    got = net.pnp_input(out)[:, :64]
    assert torch.allclose(got, torch.softmax(regions[:, 1:], dim=1))
    assert torch.allclose(got.sum(1), torch.ones(2, MAP, MAP))
    loud = dict(out, regions=torch.cat([regions[:, :1] + 50.0, regions[:, 1:]], 1))   # background dominates
    assert torch.allclose(net.pnp_input(loud)[:, :64], got)   # softmax over 65 then dropping 0 would be ~0


LAYOUTS = [   # (config, head layout, Patch-PnP layout)
    ({}, {"mask": 1, "flow": 2, "rho": 1, "regions": 65},
     [("regions", 64), ("flow", 2), ("rho", 1), ("mask", 1)]),
    ({"use_flow": False}, {"mask": 1, "rho": 1, "regions": 65}, [("regions", 64), ("rho", 1), ("mask", 1)]),
    ({"use_rho": False}, {"mask": 1, "flow": 2, "regions": 65}, [("regions", 64), ("flow", 2), ("mask", 1)]),
    ({"use_flow": False, "use_rho": False}, {"mask": 1, "regions": 65}, [("regions", 64), ("mask", 1)]),
    ({"pnp_coord2d": True}, {"mask": 1, "flow": 2, "rho": 1, "regions": 65},
     [("regions", 64), ("flow", 2), ("rho", 1), ("mask", 1), ("coord2d", 2)]),
    ({"pnp_mask": False}, {"mask": 1, "flow": 2, "rho": 1, "regions": 65},
     [("regions", 64), ("flow", 2), ("rho", 1)]),
    ({"mode": "geometric"}, {"mask": 1, "xyz": 3, "regions": 65}, [("xyz", 3), ("coord2d", 2), ("regions", 64)]),
    ({"mode": "geometric", "use_flow": False}, {"mask": 1, "xyz": 3, "regions": 65},
     [("xyz", 3), ("coord2d", 2), ("regions", 64)]),
    ({"mode": "geometric", "pnp_coord2d": False, "pnp_mask": True}, {"mask": 1, "xyz": 3, "regions": 65},
     [("xyz", 3), ("regions", 64), ("mask", 1)]),
    ({"n_regions": 8}, {"mask": 1, "flow": 2, "rho": 1, "regions": 9},
     [("regions", 8), ("flow", 2), ("rho", 1), ("mask", 1)]),
]


@pytest.mark.parametrize("kw, head, pnp", LAYOUTS, ids=lambda x: str(x) if isinstance(x, dict) else "")
def test_ablation_layouts_of_head_outputs_and_pnp_input(kw, head, pnp):
    cfg = _cfg(**kw)
    assert head_layout(cfg) == head and pnp_layout(cfg) == pnp
    net = _net(**kw)
    assert net.head_layout == head and net.pnp_layout == pnp
    assert net.head.out.out_channels == sum(head.values())
    assert net.pnp.convs[0].in_channels == sum(c for _, c in pnp)
    seen = []
    net.pnp.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    img, coord = _inputs()
    with torch.no_grad():
        out = net(img, coord)
    assert seen[0].shape == (2, sum(c for _, c in pnp), MAP, MAP)
    maps = {k for k in ("flow", "rho", "xyz") if k in out}
    assert maps == set(head) - {"mask", "regions"}
    # each named part of the Patch-PnP input is that map, in that order
    i = 0
    for name, c in pnp:
        part = seen[0][:, i:i + c]
        if name in ("rho", "mask"):
            assert torch.equal(part, out[name]), name
        elif name == "flow":                           # bounded as it enters (model.pnp_flow: tanh by default)
            assert torch.equal(part, net.pnp_flow_input(out["flow"])), name
        elif name == "coord2d":
            assert torch.equal(part, coord)
        i += c


def test_coord2d_is_required_when_in_the_layout():
    net = _net(mode="geometric")
    with pytest.raises(ValueError, match="coord"):
        net(_inputs()[0])


# ------------------------------------------------------------------------------------------------ geometric baseline
def test_geometric_xyz_is_unsquashed_and_reaches_pnp_in_each_objects_model_coordinates():
    torch.manual_seed(0)
    lo = torch.tensor([[-50.0, -40.0, -30.0], [-10.0, -20.0, 0.0]])
    size = torch.tensor([[100.0, 80.0, 60.0], [20.0, 40.0, 90.0]])
    net = ReFlow6D(_cfg(mode="geometric"), RES, n_objects=2, xyz_min=lo, xyz_size=size).eval()
    assert torch.equal(net.xyz_min, lo) and torch.equal(net.xyz_size, size)
    assert {"xyz_min", "xyz_size"} <= set(net.state_dict())          # checkpoints carry the boxes
    img, coord = _inputs()
    idx = torch.tensor([1, 0])
    with torch.no_grad():
        raw = net.split_head(net.head(net.backbone(img)), idx)
        out = net(img, coord, idx)
    assert torch.equal(out["xyz"], raw["xyz"])                        # no sigmoid
    xyz = torch.tensor([[0.0, 0.5, 1.0], [1.0, 0.25, 0.0]])[:, :, None, None].expand(2, 3, MAP, MAP)
    probe = {"xyz": xyz, "regions": out["regions"], "mask": out["mask"]}
    got = net.pnp_input(probe, coord, idx)[:, :3, 0, 0]
    expect = (xyz[:, :, 0, 0] * size[idx] + lo[idx]) / 1000.0        # metres, the sample's own object's box
    assert torch.allclose(got, expect)
    assert torch.allclose(got[0], torch.tensor([-0.010, -0.0, 0.090]), atol=1e-7)
    assert torch.equal(net.pnp_input(probe, coord, idx)[:, 3:5], coord)
    with pytest.raises(ValueError, match="\\(2, 3\\)"):
        ReFlow6D(_cfg(mode="geometric"), RES, n_objects=2, xyz_min=lo[:1])


# ------------------------------------------------------------------------------------------------ backbones
@pytest.mark.parametrize("name, channels", [("timm:resnet18", 512), ("timm:convnext_atto", 320)])
def test_timm_backbone_for_real(name, channels):
    net = _net(n_objects=2, backbone=name)
    assert isinstance(net.backbone, TimmBackbone)
    assert net.backbone.out_channels == channels and net.backbone.stride == 32
    assert net.head.features[0].in_channels == channels
    img, coord = _inputs()
    with torch.no_grad():
        assert net.backbone(img).shape == (2, channels, RES // 32, RES // 32)
        out = net(img, coord, torch.tensor([1, 0]))
    assert out["flow"].shape == (2, 2, MAP, MAP) and torch.isfinite(out["rot6d"]).all()


def test_timm_backbones_of_another_stride_or_name_are_input_errors():
    with pytest.raises(InputError, match="stride 16; the head needs 32"):
        TimmBackbone("vit_tiny_patch16_224")
    with pytest.raises(InputError, match="unknown timm model"):
        _net(backbone="timm:no_such_net")


def test_input_normalisation_follows_the_backbone():
    assert input_normalisation(ModelConfig()) == (IMAGENET_MEAN, IMAGENET_STD)
    assert input_normalisation(ModelConfig(backbone="timm:convnext_base")) == (IMAGENET_MEAN, IMAGENET_STD)
    assert input_normalisation(ModelConfig(backbone="timm:inception_v3.tf_in1k")) == ((0.5,) * 3, (0.5,) * 3)
    mean, std = input_normalisation(ModelConfig(backbone="timm:vit_base_patch16_clip_224.openai"))
    assert mean[0] == pytest.approx(0.48145466) and std[2] == pytest.approx(0.27577711)


def _fake_hf_cache(root, repo: str, state_dict) -> None:
    """What `hf download` leaves: refs/main -> snapshots/<commit>/model.safetensors."""
    from safetensors.torch import save_file

    commit = "0" * 40
    d = root / f"models--{repo.replace('/', '--')}"
    (d / "refs").mkdir(parents=True)
    (d / "refs" / "main").write_text(commit)
    (d / "snapshots" / commit).mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in state_dict.items()}, str(d / "snapshots" / commit / "model.safetensors"))


def test_pretrained_timm_weights_come_from_the_hugging_face_cache(tmp_path, monkeypatch):
    from huggingface_hub import constants

    timm = import_timm()
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(InputError) as e:
        _net(backbone="timm:resnet18", pretrained=True)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(tmp_path / "hub" / "models--timm--resnet18.a1_in1k") + ": ")
    assert "nothing can be downloaded" in msg and "model.backbone_ckpt" in msg
    torch.manual_seed(5)
    src = timm.create_model("resnet18")        # a classifier checkpoint, as the hub holds it
    _fake_hf_cache(tmp_path / "hub", "timm/resnet18.a1_in1k", src.state_dict())
    net = _net(backbone="timm:resnet18", pretrained=True)
    assert torch.equal(net.backbone.net.layer4[1].conv2.weight, src.layer4[1].conv2.weight)
    # the same file as model.backbone_ckpt (timm's loader: classifier dropped), and a features-only state dict
    f = next((tmp_path / "hub").rglob("model.safetensors"))
    assert torch.equal(_net(backbone="timm:resnet18", backbone_ckpt=str(f)).backbone.net.conv1.weight,
                       src.conv1.weight)
    torch.save(net.backbone.net.state_dict(), tmp_path / "features.pth")
    again = _net(seed=9, backbone="timm:resnet18", backbone_ckpt=str(tmp_path / "features.pth"))
    assert torch.equal(again.backbone.net.layer1[0].conv1.weight, net.backbone.net.layer1[0].conv1.weight)
    torch.save({"x": torch.zeros(2)}, tmp_path / "junk.pth")
    with pytest.raises(InputError, match=r"no tensor of this checkpoint matches .* \(timm's loader: \d+ tensors"):
        _net(backbone="timm:resnet18", backbone_ckpt=str(tmp_path / "junk.pth"))


def test_pretrained_torch_only_resnet_takes_torchvisions_file_from_the_torch_hub_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    with pytest.raises(InputError) as e:
        _net(pretrained=True)
    assert str(e.value).startswith(str(tmp_path / "checkpoints" / "resnet18-f37072fd.pth") + ": ")
    assert "\n" not in str(e.value)
    src = _net(seed=4).backbone
    (tmp_path / "checkpoints").mkdir()
    torch.save(src.state_dict(), tmp_path / "checkpoints" / "resnet18-f37072fd.pth")
    assert torch.equal(_net(pretrained=True).backbone.layer3[0].conv1.weight, src.layer3[0].conv1.weight)
    # torchvision's files carry no num_batches_tracked; a file without layer4 is refused, not half loaded
    sd = {k: v for k, v in src.state_dict().items() if not k.endswith("num_batches_tracked")}
    torch.save(sd, tmp_path / "checkpoints" / "resnet18-f37072fd.pth")
    assert torch.equal(_net(pretrained=True).backbone.layer4[0].conv1.weight, src.layer4[0].conv1.weight)
    torch.save({k: v for k, v in sd.items() if not k.startswith("layer4")}, tmp_path / "part.pth")
    with pytest.raises(InputError, match="fits the backbone only in part: .* e.g. layer4"):
        _net(backbone_ckpt=str(tmp_path / "part.pth"))


# ------------------------------------------------------------------------------------------------ config keys
def test_model_config_keys():
    m = config_from_dict({}).model
    assert (m.class_aware, m.pretrained, m.pnp_coord2d, m.pnp_mask) == (True, False, "auto", "auto")
    m = config_from_dict({"model": {"pnp_coord2d": True, "pnp_mask": False, "class_aware": False}}).model
    assert (m.pnp_coord2d, m.pnp_mask, m.class_aware) == (True, False, False)
    for bad in (1, "yes", None):
        with pytest.raises(InputError, match="model.pnp_coord2d: expected true, false or auto"):
            config_from_dict({"model": {"pnp_coord2d": bad}})
    with pytest.raises(InputError, match="model.class_aware"):
        config_from_dict({"model": {"class_aware": "auto"}})


# ------------------------------------------------------------------------------------------------ Patch-PnP input
def _maps(B=2, seed=3):
    g = torch.Generator().manual_seed(seed)
    return {"mask": torch.rand(B, 1, MAP, MAP, generator=g),
            "flow": 40 * torch.randn(B, 2, MAP, MAP, generator=g),
            "rho": torch.rand(B, 1, MAP, MAP, generator=g), "regions": torch.randn(B, 65, MAP, MAP, generator=g)}


def test_tanh_flow_reaches_pnp_bounded_and_in_fractions_of_the_crop():
    from reflow6d.model import PNP_FLOW_SCALE

    out = _maps()
    assert ModelConfig().pnp_flow == "tanh"          # the default since the learner-recipe study
    raw, tanh = _net(pnp_flow="raw"), _net()
    flow_at = [i for i, (n, _) in enumerate(raw.pnp_layout) if n == "flow"][0]
    start = sum(c for _, c in raw.pnp_layout[:flow_at])
    x_raw, x_tanh = raw.pnp_input(out)[:, start:start + 2], tanh.pnp_input(out)[:, start:start + 2]
    assert torch.equal(x_raw, out["flow"]) and x_raw.abs().max() > 50
    assert x_tanh.abs().max() <= 1.0
    assert torch.allclose(x_tanh, torch.tanh(out["flow"] / (PNP_FLOW_SCALE * MAP)))
    # the same flow in a crop mapped to twice the map size is twice the pixels: the same PnP input
    big = ReFlow6D(_cfg(pnp_flow="tanh"), 2 * RES)
    assert torch.allclose(big.pnp_input(dict(out, flow=2 * out["flow"]))[:, start:start + 2], x_tanh)


def test_pnp_detach_stops_the_pose_gradient_at_the_maps():
    img, _ = _inputs()
    for detach in (False, True):
        net = _net(pnp_detach=detach).train()
        out = net(img)
        (out["rot6d"].sum() + out["site"].sum()).backward()
        head_grad = sum(float(p.grad.abs().sum()) for p in net.head.parameters() if p.grad is not None)
        pnp_grad = sum(float(p.grad.abs().sum()) for p in net.pnp.parameters())
        assert pnp_grad > 0
        assert (head_grad == 0) == detach


def test_gt_maps_replace_the_predicted_ones_in_the_pnp_input():
    from reflow6d.model import gt_pnp_maps

    net = _net()
    g = torch.Generator().manual_seed(5)
    batch = {"mask": (torch.rand(2, 1, MAP, MAP, generator=g) > 0.5).float(),
             "flow": torch.randn(2, 2, MAP, MAP, generator=g), "rho": torch.rand(2, 1, MAP, MAP, generator=g),
             "xyz": torch.rand(2, 3, MAP, MAP, generator=g),
             "regions": torch.randint(0, 65, (2, MAP, MAP), generator=g)}
    gt = gt_pnp_maps(batch, 64)
    x = net.pnp_input(_maps(), maps=gt)
    labels = batch["regions"]
    onehot = x[:, :64]
    assert torch.equal(onehot.sum(1), (labels > 0).float())            # background: no region
    fg = labels > 0
    assert torch.equal(onehot.argmax(1)[fg], labels[fg] - 1)
    assert torch.equal(x[:, 64:66], net.pnp_flow_input(batch["flow"])) and torch.equal(x[:, 66:67], batch["rho"])
    assert torch.equal(x[:, 67:68], batch["mask"])


def test_gdrn_pnp_init_is_gdrns():
    net = _net(pnp_init="gdrn")
    assert abs(float(net.pnp.convs[0].weight.std()) - 0.001) < 2e-4
    assert abs(float(net.pnp.rot.weight.std()) - 0.01) < 2e-3
    assert float(net.pnp.fc[1].bias.abs().max()) == 0.0
    assert float(_net().pnp.convs[0].weight.std()) > 0.01    # torch's default (kaiming uniform)


def test_checkpoints_from_before_pnp_flow_keep_raw_flow():
    from reflow6d.config import config_from_checkpoint

    old = {"model": {k: v for k, v in dataclasses.asdict(ModelConfig()).items() if k != "pnp_flow"}}
    assert config_from_checkpoint(old, "old.pt").model.pnp_flow == "raw"
    new = {"model": dict(dataclasses.asdict(ModelConfig()), pnp_flow="tanh")}
    assert config_from_checkpoint(new, "new.pt").model.pnp_flow == "tanh"
