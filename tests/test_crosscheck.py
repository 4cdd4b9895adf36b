"""Mitsuba 3 cross-check: the tracer against the analytic sphere, and the command on a tiny sphere dataset."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from matting_render import io
from matting_render.analytic import sphere_refraction
from matting_render.cli import main
from matting_render.mitsuba_render import render_rho, trace_refraction
from matting_render.mitsuba_setup import find_libllvm, select_variant

W, H = 64, 48
K = np.array([[110.0, 0.0, 31.3], [0.0, 110.0, 23.6], [0.0, 0.0, 1.0]])
RADIUS, SCREEN, IOR, MARGIN = 25.0, 450.0, 1.5, 64
# (image id, [(centre mm, rotation vector)]): image 0 holds two instances, image 1 one.
IMAGES = {0: [((-14.0, -3.0, 260.0), (0.3, -0.2, 0.5)), ((18.0, 6.0, 300.0), (0.0, 1.0, 0.0))],
          1: [((2.0, 4.0, 280.0), (-0.7, 0.1, 0.2))]}


def _rot(rv):
    import cv2

    return cv2.Rodrigues(np.asarray(rv, np.float64))[0]


def _sphere_ply(path):
    """The REFERENCE's fine smooth UV sphere (256 x 128 segments), centred on its bounding-box centre, mm."""
    trimesh.creation.uv_sphere(radius=RADIUS, count=[256, 128]).export(path)


def _analytic_matte(center, ior=IOR):
    flow, valid, mask = sphere_refraction(K, W, H, center, RADIUS, ior, SCREEN)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    qu, qv = u + flow[..., 0], v + flow[..., 1]
    # what a Gray-code screen with this margin can decode
    valid &= (qu >= -0.5 - MARGIN) & (qu <= W - 0.5 + MARGIN) & (qv >= -0.5 - MARGIN) & (qv <= H - 0.5 + MARGIN)
    return np.where(valid[..., None], flow, 0.0), valid, mask


@pytest.fixture(scope="module")
def sphere_dataset(tmp_path_factory):
    """Tiny BOP dataset: analytic flow / valid / mask, rho from an independent Mitsuba render (other seed)."""
    root = tmp_path_factory.mktemp("xc") / "ds"
    (root / "models").mkdir(parents=True)
    _sphere_ply(root / "models" / "obj_000001.ply")
    io.write_json(root / "models" / "models_info.json", {"1": {
        "diameter": 2 * RADIUS, "min_x": -RADIUS, "min_y": -RADIUS, "min_z": -RADIUS,
        "size_x": 2 * RADIUS, "size_y": 2 * RADIUS, "size_z": 2 * RADIUS, "symmetries_continuous": []}})
    io.write_json(root / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
                                         "width": W, "height": H, "depth_scale": 0.1})
    sc = root / "test" / "000000"
    gt, cam, rfa = {}, {}, {}
    for im_id, insts in IMAGES.items():
        gt[str(im_id)], rfa[str(im_id)] = [], []
        cam[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
        for k, (c, rv) in enumerate(insts):
            R = _rot(rv)
            gt[str(im_id)].append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": list(c), "obj_id": 1})
            rfa[str(im_id)].append({"obj_id": 1, "screen_depth_mm": SCREEN, "ior": IOR,
                                    "code": {"subpixel": 4, "margin": MARGIN},
                                    "renderer": {"engine": "analytic+mitsuba"}})
            flow, valid, mask = _analytic_matte(c)
            rho = render_rho(root / "models" / "obj_000001.ply", R, c, K, W, H, SCREEN, IOR, spp=2048,
                             pixels=mask, margin_px=MARGIN, seed=12345)
            stem = f"{im_id:06d}_{k:06d}"
            io.write_flow_exr(sc / "flow" / f"{stem}.exr", flow, valid)
            io.write_gray_exr(sc / "rho" / f"{stem}.exr", rho)
            io.write_png(sc / "mask" / f"{stem}.png", mask.astype(np.uint8) * 255, rgb=False)
    io.write_json(sc / "scene_gt.json", gt)
    io.write_json(sc / "scene_camera.json", cam)
    io.write_json(sc / "scene_rfa.json", rfa)
    return root


def _run(args):
    return CliRunner().invoke(main, ["crosscheck", *map(str, args)], catch_exceptions=False)


@pytest.mark.mitsuba
def test_tracer_matches_analytic_sphere(tmp_path):
    """(a) Mitsuba's refraction of a smooth 256x128 UV sphere against the exact two-Snell sphere, 96x72."""
    ply = tmp_path / "sphere.ply"
    trimesh.creation.uv_sphere(radius=55.0, count=[256, 128]).export(ply)
    Kb = np.array([[110.0, 0, 47.3], [0, 110.0, 35.8], [0, 0, 1]])
    c = np.array([4.0, -3.0, 300.0])
    R = _rot((0.4, 0.3, -0.8))            # the UV poles off the optical axis; the sphere does not care
    flow, valid, mask = trace_refraction(ply, R, c, Kb, 96, 72, 600.0, 1.5)
    fa, va, ma = sphere_refraction(Kb, 96, 72, c, 55.0, 1.5, 600.0)
    assert ma.sum() > 1000
    assert (mask & ma).sum() / (mask | ma).sum() >= 0.995
    both = valid & va
    assert both.sum() >= 0.98 * va.sum()
    epe = np.linalg.norm(flow - fa, axis=-1)[both]
    assert np.median(epe) <= 0.1
    assert np.percentile(epe, 90) <= 0.5
    assert np.abs(fa[both]).max() > 20        # the flow is large, so the agreement means something
    assert not valid[~mask].any() and (flow[~valid] == 0).all()


@pytest.mark.mitsuba
def test_scalar_variant_traces_like_llvm(tmp_path):
    """The scalar_rgb fallback runs the same kernel ray by ray and gives the same answer."""
    ply = tmp_path / "sphere.ply"
    trimesh.creation.uv_sphere(radius=25.0, count=[64, 32]).export(ply)
    Ks = np.array([[28.0, 0, 11.3], [0, 28.0, 8.8], [0, 0, 1]])
    args = (ply, np.eye(3), (2.0, -1.0, 300.0), Ks, 24, 18, 600.0, 1.5)
    f1, v1, m1 = trace_refraction(*args, variant="llvm_ad_rgb")
    f2, v2, m2 = trace_refraction(*args, variant="scalar_rgb")
    select_variant("llvm_ad_rgb")
    assert m1.sum() > 5
    assert (m1 == m2).all() and (v1 == v2).all()
    assert np.abs(f1 - f2).max() < 1e-3


def test_find_libllvm_takes_newest_usable(tmp_path):
    for name in ["libLLVM-15.so", "libLLVM-19.so", "libLLVM.so.17.1", "libLLVM-14.0.6.so.1"]:
        (tmp_path / name).write_bytes(b"")
    assert find_libllvm([str(tmp_path / "libLLVM*")]) == str(tmp_path / "libLLVM-19.so")
    (tmp_path / "libLLVM-19.so").unlink()
    assert find_libllvm([str(tmp_path / "libLLVM*")]) == str(tmp_path / "libLLVM.so.17.1")
    (tmp_path / "libLLVM.so.17.1").unlink()
    assert find_libllvm([str(tmp_path / "libLLVM*")]) is None    # 15 aborts drjit, 14 too old


@pytest.mark.mitsuba
def test_crosscheck_passes_on_sphere_dataset(sphere_dataset, tmp_path):
    """(b) the command agrees with a dataset made from the analytic solution."""
    report = tmp_path / "rep.json"
    res = _run([sphere_dataset, "--report", report, "--rho-spp", 512])
    assert res.exit_code == 0, res.output
    rep = json.loads(report.read_text())
    assert rep["passed"] and rep["variant"] in ("llvm_ad_rgb", "scalar_rgb")
    assert len(rep["instances"]) == 3
    for r in rep["instances"]:
        assert r["epe_median"] <= 0.1 and r["mask_iou"] >= 0.99 and r["rho_mae"] <= 0.02
        assert r["compared_px"] > 200
        assert (tmp_path / "rep_heatmaps" / (r["instance"].replace("/", "_") + ".png")).is_file()
    assert "overall" in res.output and str(report) in res.output


@pytest.mark.mitsuba
def test_crosscheck_fails_on_shifted_flow(sphere_dataset, tmp_path):
    """(c) 2 px more dx in one instance fails that instance only."""
    ds = tmp_path / "ds"
    shutil.copytree(sphere_dataset, ds)
    p = ds / "test" / "000000" / "flow" / "000000_000001.exr"
    flow, valid = io.read_flow_exr(p)
    io.write_flow_exr(p, flow + np.array([2.0, 0.0], np.float32), valid)
    res = _run([ds, "--report", tmp_path / "r.json", "--rho-spp", 0])
    assert res.exit_code == 1, res.output
    rep = json.loads((tmp_path / "r.json").read_text())
    bad = [r["instance"] for r in rep["instances"] if not r["passed"]]
    assert bad == ["test/000000/000000_000001"]
    assert abs(rep["instances"][1]["epe_median"] - 2.0) < 0.1


@pytest.mark.mitsuba
def test_crosscheck_fails_on_wrong_ior(sphere_dataset, tmp_path):
    """(d) scene_rfa.json says 1.4 while the matte was made with 1.5."""
    ds = tmp_path / "ds"
    shutil.copytree(sphere_dataset, ds)
    p = ds / "test" / "000000" / "scene_rfa.json"
    rfa = json.loads(p.read_text())
    for insts in rfa.values():
        for r in insts:
            r["ior"] = 1.4
    p.write_text(json.dumps(rfa))
    res = _run([ds, "--views", 1, "--report", tmp_path / "r.json", "--rho-spp", 256])
    assert res.exit_code == 1, res.output
    rep = json.loads((tmp_path / "r.json").read_text())
    assert len(rep["instances"]) == 2 and not any(r["passed"] for r in rep["instances"])
    assert all(r["epe_median"] > 0.25 for r in rep["instances"])


@pytest.mark.mitsuba
def test_crosscheck_missing_file_is_input_error(sphere_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(sphere_dataset, ds)
    (ds / "test" / "000000" / "rho" / "000001_000000.exr").unlink()
    res = _run([ds, "--report", tmp_path / "r.json"])
    assert res.exit_code == 2
    assert "000001_000000.exr: file not found" in res.output
    assert not (tmp_path / "r.json").exists()


@pytest.mark.mitsuba
def test_crosscheck_without_scene_rfa_is_input_error(sphere_dataset, tmp_path):
    """The screen depth and IOR come from scene_rfa.json: without it the command refuses, naming the file."""
    ds = tmp_path / "ds"
    shutil.copytree(sphere_dataset, ds)
    (ds / "test" / "000000" / "scene_rfa.json").unlink()
    res = _run([ds, "--split", "test", "--report", tmp_path / "r.json"])
    assert res.exit_code == 2
    assert "000000/scene_rfa.json: file not found" in res.output
    assert not (tmp_path / "r.json").exists()


@pytest.mark.mitsuba
def test_tir_stop_invalidates_only_tir_pixels(tmp_path):
    """--tir stop (Cycles' Refraction BSDF) drops the pixels whose path totally reflects, nothing else."""
    ply = tmp_path / "box.ply"
    trimesh.creation.box(extents=(40.0, 40.0, 40.0)).export(ply)
    args = (ply, _rot((0.6, 0.8, 0.0)), (0.0, 0.0, 250.0), K, W, H, 450.0, 1.5)
    f1, v1, m1 = trace_refraction(*args)
    f2, v2, m2 = trace_refraction(*args, tir_reflects=False)
    assert (m1 == m2).all() and m1.sum() > 300
    assert (v2 <= v1).all() and v2.sum() < v1.sum()
    assert (f1[v2] == f2[v2]).all()
