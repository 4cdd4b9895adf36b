"""Mitsuba 3 cross-check: the tracer against the analytic sphere, the command on a tiny sphere dataset and on tiny
Blender renders (stock: passes with the defaults; deliberately wrong copies: fail), and the rho noise model."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from click.testing import CliRunner

from matting_render import io
from matting_render.cli import main
from matting_render.crosscheck.analytic import sphere_refraction
from matting_render.crosscheck.compare import (
    DEFAULT_THRESHOLDS,
    RhoSums,
    bias_core,
    rho_noise_sigma,
    threshold_failures,
)
from matting_render.crosscheck.mitsuba_render import render_rho, trace_refraction
from matting_render.crosscheck.mitsuba_setup import find_libllvm, select_variant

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
                                    "renderer": {"engine": "analytic+mitsuba", "rho_samples": 2048}})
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
    res = _run([sphere_dataset, "--report", report, "--rho-samples", 512])
    assert res.exit_code == 0, res.output
    rep = json.loads(report.read_text())
    assert rep["passed"] and rep["variant"] in ("llvm_ad_rgb", "scalar_rgb")
    assert rep["format"] == "crosscheck/2" and rep["tir"] == "stop"
    assert len(rep["instances"]) == 3
    for r in rep["instances"]:
        assert r["epe_median"] <= 0.1 and r["mask_iou"] >= 0.99 and r["rho_mae"] <= 0.02
        assert r["rho_samples_dataset"] == 2048 and abs(r["rho_bias"]) <= 0.005
        assert r["rho_mae_inliers"] <= 1.25 * r["rho_mae_expected"] + 0.001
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
    res = _run([ds, "--views", 1, "--report", tmp_path / "r.json", "--rho-samples", 256])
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


@pytest.mark.mitsuba
def test_crosscheck_without_rho_samples_is_input_error(sphere_dataset, tmp_path):
    """rho is judged against the noise of the dataset's sample count: without renderer.rho_samples the command
    refuses before rendering (unless told the count, or told to skip rho)."""
    ds = tmp_path / "ds"
    shutil.copytree(sphere_dataset, ds)
    p = ds / "test" / "000000" / "scene_rfa.json"
    rfa = json.loads(p.read_text())
    del rfa["1"][0]["renderer"]["rho_samples"]
    p.write_text(json.dumps(rfa))
    res = _run([ds, "--report", tmp_path / "r.json"])
    assert res.exit_code == 2
    assert "scene_rfa.json: image 1 instance 0: no renderer.rho_samples" in res.output
    assert not (tmp_path / "r.json").exists()
    res = _run([ds, "--report", tmp_path / "r.json", "--rho-samples", 256, "--dataset-rho-samples", 2048])
    assert res.exit_code == 0


# ----------------------------------------------------------------------------------------------- rho noise model
def test_rho_noise_model_matches_binomial_sampling():
    """Two independent renders of the same rho (Bernoulli samples, n1 and n2 per pixel): the MAE equals the
    expected sigma sqrt(2/pi), no pixel is an outlier, the bias is within its noise; so the checks pass on noise."""
    rng = np.random.default_rng(0)
    rho = rng.uniform(0.02, 0.98, 20000)
    for n1, n2 in ((16, 1024), (32, 1024), (1024, 1024)):
        a, b = rng.binomial(n1, rho) / n1, rng.binomial(n2, rho) / n2
        s = RhoSums()
        s.add(a - b, rho_noise_sigma(a, b, n1, n2))
        m = s.metrics()
        assert 0.9 <= m["rho_mae_inliers"] / m["rho_mae_expected"] <= 1.1, (n1, m)
        assert m["rho_outlier_frac"] < 1e-3 and abs(m["rho_bias"]) <= 3 * m["rho_bias_sigma"], (n1, m)
        assert threshold_failures(dict(m, epe_median=0.1, epe_p95=0.2, mask_iou=1.0), DEFAULT_THRESHOLDS) == []
        # 5 % darker: the bias check fails; 4x the noise the sample counts allow: the MAE check fails
        s2 = RhoSums()
        s2.add(0.95 * a - b, rho_noise_sigma(0.95 * a, b, n1, n2))
        assert any(f.startswith("rho_bias") for f in threshold_failures(s2.metrics(), DEFAULT_THRESHOLDS))
        s3 = RhoSums()
        s3.add(a - b, rho_noise_sigma(a, b, 16 * n1, n2))
        assert any(f.startswith("rho_mae_inliers") for f in threshold_failures(s3.metrics(), DEFAULT_THRESHOLDS))


def test_rho_bias_is_judged_away_from_silhouettes_and_the_reflection_rim():
    """A pixel filter's difference at the silhouette (every edge pixel +0.03) leaves the bias alone; the same
    offset on the core pixels fails it. Invalid-flow pixels (the rim of total internal reflection) count as edges."""
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    valid = mask.copy()
    valid[15, 15] = False
    core = bias_core(mask, valid, valid)
    assert core.sum() == 18 * 18 - 9 and not core[10].any() and not core[14:17, 14:17].any()
    rng = np.random.default_rng(1)
    b = rng.uniform(0.3, 0.9, mask.shape)
    a = np.clip(b + rng.normal(0, 0.002, mask.shape), 0, 1)
    for offset_where, fails in ((mask & ~core, False), (core, True)):
        s = RhoSums()
        d = np.where(offset_where, a + 0.03, a) - b
        s.add(d[mask], np.full(int(mask.sum()), 0.002), core[mask])
        failures = threshold_failures(dict(s.metrics(), epe_median=0.1, epe_p95=0.2, mask_iou=1.0),
                                      dict(DEFAULT_THRESHOLDS, max_rho_outliers=None, rho_mae_margin=None))
        assert any(f.startswith("rho_bias") for f in failures) == fails, failures


# ----------------------------------------------------------------------------------------------- Blender renders
REPO = Path(__file__).resolve().parent.parent
TINY_RHO_SAMPLES = 128


def _render_tiny(tmp: Path, name: str, ior: float) -> Path:
    """configs/datasets/demo.yaml (160x120) with one test image and few samples, rendered by Blender at `ior`."""
    data = yaml.safe_load((REPO / "configs" / "datasets" / "demo.yaml").read_text())
    data["splits"] = {"test": {"views": 1, "seed": 2}}
    data["render"].update(ior=ior, rgb_samples=4, denoise=False, rho_samples=TINY_RHO_SAMPLES)
    cfg = tmp / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp / name
    r = subprocess.run([sys.executable, "-m", "matting_render.cli", "render", "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def blender_datasets(tmp_path_factory):
    """(stock render, a render at IOR 1.45 whose scene_rfa.json says 1.5)."""
    tmp = tmp_path_factory.mktemp("xc_blender")
    good, wrong = _render_tiny(tmp, "ior150", 1.5), _render_tiny(tmp, "ior145", 1.45)
    p = wrong / "test" / "000000" / "scene_rfa.json"
    rfa = json.loads(p.read_text())
    assert {e["ior"] for v in rfa.values() for e in v} == {1.45}
    for v in rfa.values():
        for e in v:
            e["ior"] = 1.5
    p.write_text(json.dumps(rfa))
    return good, wrong


def _crosscheck(ds, tmp_path, *args) -> tuple[int, dict]:
    res = _run([ds, "--report", tmp_path / "r.json", *args])
    assert res.exit_code in (0, 1), res.output
    return res.exit_code, json.loads((tmp_path / "r.json").read_text())


def _failed(rep) -> list[str]:
    return [f.split()[0] for f in rep["overall"]["failures"]]


@pytest.mark.blender
@pytest.mark.mitsuba
def test_stock_blender_render_passes_with_defaults(blender_datasets, tmp_path):
    code, rep = _crosscheck(blender_datasets[0], tmp_path)
    assert code == 0, rep["overall"]
    o = rep["overall"]
    assert rep["tir"] == "stop" and rep["rho_spp"] == 1024
    assert rep["instances"][0]["rho_samples_dataset"] == TINY_RHO_SAMPLES
    assert o["valid_agreement"] >= 0.99 and o["epe_median"] <= 0.15 and o["mask_iou"] >= 0.99
    assert o["rho_mae_inliers"] <= 1.25 * o["rho_mae_expected"] and abs(o["rho_bias"]) <= 0.005


def _copy_with_file(dataset, tmp_path, kind: str):
    """A copy of `dataset` to damage, and the path of its first test instance's `kind` file."""
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    return ds, ds / "test" / "000000" / kind / "000000_000000.exr"


@pytest.mark.blender
@pytest.mark.mitsuba
def test_dimmed_rho_fails(blender_datasets, tmp_path):
    """rho x 0.95: biased, so the bias check fails (the flow still passes)."""
    ds, p = _copy_with_file(blender_datasets[0], tmp_path, "rho")
    io.write_gray_exr(p, 0.95 * io.read_gray_exr(p))
    code, rep = _crosscheck(ds, tmp_path)
    assert code == 1 and "rho_bias" in _failed(rep), rep["overall"]
    assert not {"epe_median", "epe_p95", "mask_iou"} & set(_failed(rep))
    assert rep["overall"]["rho_bias"] < -0.02


@pytest.mark.blender
@pytest.mark.mitsuba
def test_flow_off_by_one_pixel_fails(blender_datasets, tmp_path):
    ds, p = _copy_with_file(blender_datasets[0], tmp_path, "flow")
    flow, valid = io.read_flow_exr(p)
    io.write_flow_exr(p, np.where(valid[..., None], flow + np.array([1.0, 0.0], np.float32), flow), valid)
    code, rep = _crosscheck(ds, tmp_path, "--rho-samples", 0)
    assert code == 1 and {"epe_median", "epe_p95"} <= set(_failed(rep)), rep["overall"]
    assert abs(rep["overall"]["epe_median"] - 1.0) < 0.15


@pytest.mark.blender
@pytest.mark.mitsuba
def test_matte_rendered_at_another_ior_fails(blender_datasets, tmp_path):
    """Mattes rendered at IOR 1.45 while scene_rfa.json says 1.5: less Fresnel reflection, so rho is brighter
    than Mitsuba's at 1.5 (bias); the flow differs too, though within the flow targets on this small instance."""
    code, rep = _crosscheck(blender_datasets[1], tmp_path)
    assert code == 1 and "rho_bias" in _failed(rep), rep["overall"]
    _, good = _crosscheck(blender_datasets[0], tmp_path)
    assert rep["overall"]["epe_p95"] > 2 * good["overall"]["epe_p95"]
    assert rep["overall"]["rho_bias"] > 0.01


@pytest.mark.blender
@pytest.mark.mitsuba
def test_rho_noisier_than_recorded_fails(blender_datasets, tmp_path):
    """The same rho said to have 32x the samples it has: its noise is far above what that count allows. (Mitsuba
    at 4096 spp, so that its own noise does not hide the dataset's; Cycles' stratified samples are less noisy than
    the independent ones the expected MAE assumes, so the margin is smaller than 32x suggests.)"""
    code, rep = _crosscheck(blender_datasets[0], tmp_path, "--dataset-rho-samples", 32 * TINY_RHO_SAMPLES,
                            "--rho-samples", 4096)
    assert code == 1 and _failed(rep) == ["rho_mae_inliers"], rep["overall"]
