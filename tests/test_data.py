"""Crops (flow vectors rescaled, positions right) and targets of the BOP matte loader."""
import numpy as np
import pytest
import torch
from bop_fixture import write_fixture

from matting_render import bop
from matting_render.errors import InputError
from reflow6d import data as D
from reflow6d import geometry


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("bop") / "ds", n_images=4, n_objects=2)


def _linear_flow(H, W):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([0.05 * u - 3.0, -0.04 * v + 2.0], -1)


def test_flow_survives_crop_exactly_at_integer_positions():
    H, W = 120, 160
    flow = _linear_flow(H, W)
    c, side, res = np.array([80.0, 60.0]), 64.0, 32  # s = 0.5: crop pixel i <- image pixel 2 i - 31 + c
    M = D.crop_matrix(c, side, res)
    out = D.crop_flow(flow, M, res)
    i = np.arange(res)
    u, v = 2 * i - 31 + c[0], 2 * i - 31 + c[1]
    expect = 0.5 * np.stack(np.broadcast_arrays(0.05 * u[None, :] - 3.0, -0.04 * v[:, None] + 2.0), -1)
    assert np.abs(out - expect).max() < 1e-5
    # the inverse map gives the same positions
    assert np.abs(D.crop_pixel_to_image(res, c, side)[..., 0][0] - u).max() < 1e-9


def test_flow_survives_crop_and_resize_at_any_scale():
    H, W = 120, 160
    flow = _linear_flow(H, W)
    c, side, res = np.array([71.3, 52.8]), 47.0, 64
    s = res / side
    out = D.crop_flow(flow, D.crop_matrix(c, side, res), res)
    p = np.round(D.crop_pixel_to_image(res, c, side))  # nearest source pixel of each crop pixel
    expect = s * np.stack([0.05 * p[..., 0] - 3.0, -0.04 * p[..., 1] + 2.0], -1)
    assert np.abs(out - expect).max() < 1e-4


def test_a_marked_pixel_and_its_flow_land_where_the_affine_map_says():
    H, W = 100, 140
    flow = np.zeros((H, W, 2))
    p0, f0 = np.array([90, 40]), np.array([6.0, -4.0])
    flow[p0[1] - 1:p0[1] + 2, p0[0] - 1:p0[0] + 2] = f0  # 3x3 spot so that nearest sampling hits it
    c, side, res = np.array([70.0, 50.0]), 80.0, 80  # s = 1 (crop shifted only)
    M = D.crop_matrix(c, side, res)
    q = M[:, :2] @ p0 + M[:, 2]
    out = D.crop_flow(flow, M, res)
    assert np.allclose(out[int(round(q[1])), int(round(q[0]))], f0)
    # halving the crop resolution halves the vectors; the spot moves to s * (p - c) + (res - 1) / 2
    M2 = D.crop_matrix(c, side, res // 2)
    q2 = M2[:, :2] @ p0 + M2[:, 2]
    out2 = D.crop_flow(flow, M2, res // 2)
    assert np.allclose(out2[int(round(q2[1])), int(round(q2[0]))], f0 / 2)


def test_dataset_targets_are_consistent(fixture_root):
    cfg = D.DataConfig(input_res=64, augment=False)
    ds = D.BOPMatteDataset(fixture_root, [1, 2], cfg)
    assert len(ds) == 4 and sorted({i.obj_id for i in ds.instances}) == [1, 2]
    s = ds[1]
    n = 16
    assert s["img"].shape == (3, 64, 64) and s["flow"].shape == (2, n, n) and s["regions"].shape == (n, n)
    # SITE target decodes to the GT translation
    t = geometry.site_decode(s["site"].double(), s["K"].double(), s["center"].double(), s["box_wh"].double(),
                             s["side"].double(), n) * D.T_UNIT
    assert torch.allclose(t, s["t"].double(), rtol=1e-5)
    # regions: labels 1..64 exactly inside the pixels that have model coordinates, 0 elsewhere
    lab, has = s["regions"].numpy(), s["xyz_valid"][0].numpy() > 0
    assert has.sum() > 10 and (lab[has] >= 1).all() and (lab[~has] == 0).all() and lab.max() <= 64
    # flow in map-side units matches the full-image flow scaled by the crop
    ins = ds.instances[1]
    fr = ds.load_frame(1)
    M = D.crop_matrix(s["center"].numpy(), float(s["side"]), n)
    assert np.allclose(s["flow"].numpy().transpose(1, 2, 0) * n, D.crop_flow(fr["flow"], M, n), atol=1e-5)
    assert ins.obj_id == 2


def test_augmented_sample_changes_background_but_not_targets(fixture_root):
    torch.manual_seed(0)
    cfg = D.DataConfig(input_res=64, augment=True, bg_replace=1.0, color_jitter=0.0, dzi_scale=0, dzi_shift=0)
    ds = D.BOPMatteDataset(fixture_root, [1], cfg)
    plain = D.BOPMatteDataset(fixture_root, [1], D.DataConfig(input_res=64, augment=False))
    a, b = ds[0], plain[0]
    assert (a["img"] - b["img"]).abs().mean() > 0.1
    for k in ("mask", "flow", "rho", "regions", "site"):
        assert torch.equal(a[k], b[k]), k


def test_object_names_and_bad_input(fixture_root, tmp_path):
    assert bop.resolve_obj_ids(fixture_root, ["wedge_1"]) == [2]
    assert bop.resolve_obj_ids(fixture_root, ["1", "obj_000002"]) == [1, 2]
    assert bop.resolve_obj_ids(fixture_root, []) == [1, 2]
    with pytest.raises(InputError):
        bop.resolve_obj_ids(fixture_root, ["teapot"])
    with pytest.raises(InputError, match="split folder not found"):
        D.load_instances(fixture_root, "test", [1], 0.1)
    with pytest.raises(InputError, match="no instances"):
        D.load_instances(fixture_root, "train_pbr", [1], 1.5)


def test_fixture_xyz_reprojects_onto_its_pixels(fixture_root):
    """The fixture's geometry is exact: each xyz pixel, posed by the GT, projects back onto that pixel."""
    ds = D.BOPMatteDataset(fixture_root, [1, 2], D.DataConfig(input_res=64, augment=False))
    for i, ins in enumerate(ds.instances):
        fr = ds.load_frame(i)
        v, u = np.nonzero(fr["mask"])
        p = geometry.project(ins.K, fr["xyz"][v, u].astype(np.float64) @ ins.R.T + ins.t)
        assert len(u) > 50 and np.abs(p - np.stack([u, v], -1)).max() < 0.01
