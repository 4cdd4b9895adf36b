"""Crops (flow vectors rescaled, positions right), targets, training boxes, region centres and augmentation
(background through the matte, colour sequence) of the BOP matte loader."""
import json

import cv2
import numpy as np
import pytest
import torch
from bop_fixture import write_fixture

from matting_render import bop, io
from matting_render.backgrounds import linear_to_srgb, srgb_to_linear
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
    # flow in output-map pixels: the full-image flow scaled by the crop, not divided by the map side
    ins = ds.instances[1]
    fr = ds.load_frame(1)
    M = D.crop_matrix(s["center"].numpy(), float(s["side"]), n)
    assert np.allclose(s["flow"].numpy().transpose(1, 2, 0), D.crop_flow(fr["flow"], M, n), atol=1e-5)
    assert np.abs(s["flow"].numpy()).max() > 1.0      # the fixture bends rays by several image pixels
    # valid: the matte's valid inside the visible mask, at map resolution
    assert torch.equal(s["valid"], s["mask"] * (D.warp(fr["valid"].astype(np.uint8), M, n, nearest=True) > 0))
    assert ins.obj_id == 2


def test_pose_targets_match_the_maps_on_jittered_crops(fixture_root):
    """Dynamic Zoom-In moves and scales every training crop: on jittered crops the SITE target still decodes to
    the GT translation, and every xyz pixel of the map, posed by the R and t targets, projects onto the image pixel
    the crop took it from (within one map pixel: maps are sampled nearest)."""
    cfg = D.DataConfig(input_res=64, augment=True, color_jitter=0.0, bg_replace=0.0, dzi_scale=0.25, dzi_shift=0.25)
    ds = D.BOPMatteDataset(fixture_root, [1, 2], cfg)
    n, sides = 16, set()
    for i in range(len(ds)):
        s = ds[i]
        side, center = float(s["side"]), s["center"].double()
        sides.add(round(side, 3))
        t = geometry.site_decode(s["site"].double(), s["K"].double(), center, s["box_wh"].double(), side, n)
        assert torch.allclose(t * D.T_UNIT, s["t"].double(), rtol=1e-5)
        model = ds.models[ds.instances[i].obj_id]
        has = s["xyz_valid"][0].numpy() > 0
        xyz = s["xyz"].numpy().transpose(1, 2, 0)[has] * model.xyz_size + model.xyz_min
        iv, iu = np.nonzero(has)
        M = D.crop_matrix(center.numpy(), side, n)
        A, b = M[:, :2], M[:, 2]
        image_px = (np.stack([iu, iv], -1) - b) @ np.linalg.inv(A).T      # map pixel centre -> image pixel
        p = geometry.project(s["K"].double().numpy(), xyz @ s["R"].double().numpy().T + s["t"].double().numpy())
        assert has.sum() > 10 and np.abs(p - image_px).max() < side / n
    assert len(sides) == len(ds)        # the crops were jittered


def test_background_bank_entries_are_pure_functions_of_their_index():
    from matting_render.backgrounds import BackgroundSource

    a, b = D.BackgroundBank(BackgroundSource(), 4), D.BackgroundBank(BackgroundSource(), 4)
    draws_a = [a.linear(32, np.random.default_rng(s)) for s in range(40)]
    b.linear(32, np.random.default_rng(99))          # another history: the same entries
    draws_b = [b.linear(32, np.random.default_rng(s)) for s in range(40)]
    assert all(np.array_equal(x, y) for x, y in zip(draws_a, draws_b))
    assert len(a._entries) == 4 and all(x.shape == (32, 32, 3) and x.flags.c_contiguous for x in draws_a)
    distinct = {x.tobytes() for x in draws_a}
    assert 8 < len(distinct) <= 32                     # 4 entries x 8 orientations
    fresh = D.BackgroundBank(BackgroundSource(), 0)
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    assert np.array_equal(fresh.linear(32, rng1), BackgroundSource().linear(32, 32, rng2))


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


# ------------------------------------------------------------------------------------------------ the items
def _frame(H=120, W=160):
    """A synthetic full-image frame: linear flow, everything inside the mask, model coordinates all non-zero."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return {"rgb": np.full((H, W, 3), 0.5, np.float32), "mask": np.ones((H, W), bool), "valid": np.ones((H, W), bool),
            "flow": np.stack([0.05 * u - 3.0, -0.04 * v + 2.0], -1), "rho": np.full((H, W), 0.7, np.float32),
            "xyz": np.stack([u + 1, v + 1, u + v + 1], -1).astype(np.float32)}


def _model():
    pts = np.random.default_rng(0).uniform(-10, 10, (200, 3))
    return D.ObjectModel(1, pts, D.farthest_point_sampling(pts, 8), {}, pts.min(0), pts.max(0) - pts.min(0))


def test_flow_targets_are_output_map_pixels_exact_at_integer_positions():
    fr = _frame()
    c, side, n = np.array([80.0, 60.0]), 64.0, 32      # s = n / side = 0.5: map pixel i <- image pixel 2 i + 49
    t = D.map_targets(fr, _model(), c, side, n)
    p = D.crop_pixel_to_image(n, c, side)
    assert np.abs(p - np.round(p)).max() < 1e-9         # every map pixel centre lands on an image pixel centre
    u, v = p[..., 0].astype(int), p[..., 1].astype(int)
    assert np.array_equal(t["flow"], (0.5 * fr["flow"][v, u]).astype(np.float32))  # map px, no division by n
    assert t["valid"].all() and t["mask"].all()
    # at s = 2 the vectors double
    t2 = D.map_targets(fr, _model(), c, 16.0, n)
    p2 = np.round(D.crop_pixel_to_image(n, c, 16.0)).astype(int)
    assert np.allclose(t2["flow"], 2.0 * fr["flow"][p2[..., 1], p2[..., 0]], atol=1e-5)


def test_fps_first_centre_is_the_point_farthest_from_the_bbox_centre():
    pts = np.random.default_rng(1).uniform([0, 0, 0], [40, 20, 10], (800, 3)) + np.array([5.0, -3.0, 2.0])
    c = (pts.min(0) + pts.max(0)) / 2
    fps = D.farthest_point_sampling(pts, 6)
    d = np.linalg.norm(pts - c, axis=1)
    assert np.array_equal(fps[0], pts[np.argmax(d)]) and not np.array_equal(fps[0], pts[np.argmin(d)])
    # GDRN's init_center: the centre stays a seed of the distances (never returned)
    d = np.minimum(d, np.linalg.norm(pts - fps[0], axis=1))
    assert np.array_equal(fps[1], pts[np.argmax(d)])
    assert len({tuple(q) for q in fps}) == 6
    # an explicit centre (the model's bbox centre, as object_models passes it)
    far = D.farthest_point_sampling(pts, 1, center=np.zeros(3))[0]
    assert np.array_equal(far, pts[np.argmax(np.linalg.norm(pts, axis=1))])


def test_object_models_seed_fps_at_the_model_bbox_centre(fixture_root):
    m = D.BOPMatteDataset(fixture_root, [1], D.DataConfig(input_res=64, augment=False)).models[1]
    mesh = bop.read_model(fixture_root, 1)
    c = mesh.bounds.mean(0)
    assert np.array_equal(m.fps[0], m.points[np.argmax(np.linalg.norm(m.points - c, axis=1))])


def _edit_gt_info(root, entries: dict):
    path = root / "train_pbr" / "000000" / "scene_gt_info.json"
    info = json.loads(path.read_text())
    for im, kw in entries.items():
        info[str(im)][0].update(kw)
    path.write_text(json.dumps(info))


def test_amodal_clip_box_and_visibility_filter(tmp_path):
    root = write_fixture(tmp_path / "ds", n_images=4)          # 128 x 96 images
    _edit_gt_info(root, {0: {"visib_fract": 0.2}, 1: {"visib_fract": 0.3},
                         2: {"visib_fract": 0.31, "bbox_obj": [-10, 5, 50, 40]},
                         3: {"visib_fract": 0.9, "bbox_obj": [110, 80, 40, 30]}})
    kept = D.load_instances(root, "train_pbr", [1], 0.3)       # GDRNPP: visib_fract > FILTER_VISIB_THR
    assert [i.im_id for i in kept] == [2, 3]
    a, b = kept
    assert np.array_equal(D.training_box(a, "amodal_clip"), [0, 5, 40, 40])
    assert np.array_equal(D.training_box(b, "amodal_clip"), [110, 80, 18, 16])
    assert np.array_equal(D.training_box(a, "amodal"), [-10, 5, 50, 40])
    assert np.array_equal(D.training_box(a, "visib"), a.info["bbox_visib"])
    ds = D.BOPMatteDataset(root, [1], D.DataConfig(input_res=64, augment=False))
    assert [i.im_id for i in ds.instances] == [2, 3]           # min_visib defaults to 0.3
    s = ds[1]
    assert np.allclose(s["center"].numpy(), D.box_center([110, 80, 18, 16]))
    assert np.allclose(s["box_wh"].numpy(), [18, 16]) and float(s["side"]) == pytest.approx(18 * 1.5)
    _edit_gt_info(root, {3: {"bbox_obj": None}})
    info = root / "train_pbr" / "000000" / "scene_gt_info.json"
    info.write_text(info.read_text().replace('"bbox_obj": null, ', ""))
    with pytest.raises(InputError, match="no bbox_obj"):
        D.training_box(D.load_instances(root, "train_pbr", [1], 0.3)[1], "amodal_clip")


def test_invalid_pixels_keep_the_original_image_in_a_new_background():
    rng = np.random.default_rng(0)
    r = 24
    rgb = rng.uniform(0, 1, (r, r, 3)).astype(np.float32)
    bg = rng.uniform(0, 1, (r, r, 3)).astype(np.float32)
    flow = np.broadcast_to(np.array([2.0, -1.0], np.float32), (r, r, 2)).copy()
    rho = np.full((r, r), 0.6, np.float32)
    alpha = np.zeros((r, r), np.float32)
    alpha[4:20, 4:20] = 1.0
    invalid = np.zeros_like(alpha)
    invalid[8:12, 8:12] = 1.0                                  # total internal reflection, say
    out = D.replace_background(rgb, bg, flow, rho, alpha, invalid)
    assert np.allclose(out[8:12, 8:12], rgb[8:12, 8:12], atol=1e-5)                   # the ray never sees B
    assert np.allclose(out[14:18, 14:18], linear_to_srgb(0.6 * bg[13:17, 16:20]), atol=1e-5)  # rho B(p + flow)
    assert np.allclose(out[:3], linear_to_srgb(bg[:3]), atol=1e-5)                    # outside: B
    half = D.replace_background(rgb, bg, flow, rho, alpha, 0.5 * invalid)             # a half-invalid pixel
    mix = 0.5 * srgb_to_linear(rgb[9, 9]) + 0.5 * 0.6 * bg[8, 11]
    assert np.allclose(half[9, 9], linear_to_srgb(mix), atol=1e-5)


def test_invalid_pixels_in_a_dataset_crop(fixture_root):
    cfg = D.DataConfig(input_res=64, augment=True, bg_replace=1.0, color_jitter=0.0, dzi_scale=0, dzi_shift=0,
                       cache=True)
    ds = D.BOPMatteDataset(fixture_root, [1], cfg)
    plain = D.BOPMatteDataset(fixture_root, [1], D.DataConfig(input_res=64, augment=False))
    fr = ds.load_frame(0)
    fr["valid"] = np.zeros_like(fr["valid"])                  # every ray of the object misses the screen
    torch.manual_seed(0)
    a, b = ds[0], plain[0]
    inside = cv2.erode(D.warp(fr["mask"].astype(np.uint8), D.crop_matrix(b["center"].numpy(), float(b["side"]), 64),
                              64, nearest=True), np.ones((5, 5), np.uint8)) > 0
    assert inside.sum() > 20
    assert (a["img"] - b["img"]).abs().numpy().transpose(1, 2, 0)[inside].max() < 1e-4   # the original pixels
    assert (a["img"] - b["img"]).abs().mean() > 0.1                                    # a new background
    assert float(a["valid"].sum()) == 0


def _disc(H=200, W=200, c=(97.2, 101.7), r=37.3):
    v, u = np.mgrid[0:H, 0:W]
    return (u - c[0]) ** 2 + (v - c[1]) ** 2 <= r * r


@pytest.mark.parametrize("side, cx", [(150.0, 97.2), (40.0, 134.5)])   # shrinks (s = 0.43: the whole disc) or
def test_composited_mask_edges_are_soft(side, cx):                        # enlarges (s = 1.6: a piece of its rim)
    mask, res, c = _disc(), 64, np.array([cx, 101.7])
    s = res / side
    alpha = D.warp_soft(mask, c, side, res)
    hard = D.warp(mask.astype(np.uint8), D.crop_matrix(c, side, res), res, nearest=True).astype(np.float32)
    frac = (alpha > 0.02) & (alpha < 0.98)
    rim = min(2 * np.pi * 37.3, side) * s               # the disc's perimeter inside the crop, in crop pixels
    assert ((hard > 0) & (hard < 1)).sum() == 0 and frac.sum() > 0.5 * rim
    if side > 100:                                      # coverage: the crop keeps the disc's area
        assert alpha.sum() == pytest.approx(mask.sum() * s * s, rel=0.02)
    # white background, black object: the composite is 1 - alpha, strictly between at every fractional pixel
    zeros = np.zeros((res, res), np.float32)
    out = srgb_to_linear(D.replace_background(np.zeros((res, res, 3), np.float32), np.ones((res, res, 3), np.float32),
                                              np.zeros((res, res, 2), np.float32), zeros, alpha, zeros))[..., 0]
    assert np.allclose(out, 1 - alpha, atol=1e-4)
    assert ((out[frac] > 0.01) & (out[frac] < 0.99)).all()
    # few hard steps along the edge: neighbours that jump (almost) from object to background
    jumps = np.concatenate([np.abs(np.diff(out, axis=0)).ravel(), np.abs(np.diff(out, axis=1)).ravel()])
    hard_jumps = np.concatenate([np.abs(np.diff(hard, axis=0)).ravel(), np.abs(np.diff(hard, axis=1)).ravel()])
    assert (jumps > 0.9).sum() < 0.1 * (hard_jumps > 0.9).sum()


def test_color_augmentation_is_reproducible_and_changes_the_image(fixture_root):
    rgb = D.warp(io.to_unit_float(bop.read_rgb(bop.instances(fixture_root, "train_pbr")[0])),
                 D.crop_matrix([64, 48], 80, 64), 64, nearest=False)
    state = torch.get_rng_state()
    outs = [D.color_augment(rgb, np.random.default_rng(seed)) for seed in (7, 7, 8)]
    assert torch.equal(state, torch.get_rng_state())          # torch's global generator is left as it was
    assert np.array_equal(outs[0], outs[1]) and not np.array_equal(outs[0], outs[2])
    assert outs[0].shape == rgb.shape and outs[0].dtype == np.float32 and 0 <= outs[0].min() <= outs[0].max() <= 1
    changed = [np.abs(D.color_augment(rgb, np.random.default_rng(k)) - rgb).mean() for k in range(10)]
    assert min(changed) > 1e-3 and np.mean(changed) > 0.02
    # in the dataset: seeded by torch.manual_seed, images change, targets do not
    cfg = D.DataConfig(input_res=64, augment=True, bg_replace=0.0, color_jitter=1.0, dzi_scale=0, dzi_shift=0)
    runs = []
    for _ in range(2):
        torch.manual_seed(3)
        ds = D.BOPMatteDataset(fixture_root, [1], cfg)
        runs.append([ds[0], ds[1]])
    plain = D.BOPMatteDataset(fixture_root, [1], D.DataConfig(input_res=64, augment=False))[0]
    assert torch.equal(runs[0][0]["img"], runs[1][0]["img"]) and torch.equal(runs[0][1]["img"], runs[1][1]["img"])
    assert (runs[0][0]["img"] - plain["img"]).abs().mean() > 0.02
    for k in ("mask", "valid", "flow", "rho", "regions", "site"):
        assert torch.equal(runs[0][0][k], plain[k]), k
