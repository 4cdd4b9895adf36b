"""End to end: a tiny BOP dataset rendered by real Blender (2 objects, 2 views per split, 128x96).

One render per session (module fixture); a second run is killed after its first image and resumed, and must end
with exactly the same JSONs and a complete set of files.
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from matting_render.cli import main
from matting_render.io import read_exr, read_flow_exr, read_gray_exr, read_image

REPO = Path(__file__).resolve().parent.parent
SPLITS = ("train_pbr", "test")


def tiny_config(tmp: Path) -> Path:
    data = yaml.safe_load((REPO / "configs" / "datasets" / "demo.yaml").read_text())
    data["camera"] = {"width": 128, "height": 96, "fx": 120.0, "fy": 120.0, "cx": 63.5, "cy": 47.5}
    data["splits"] = {"train_pbr": {"views": 2, "seed": 1}, "test": {"views": 2, "seed": 2}}
    # rho noise would dominate the validate PSNR and the Mitsuba rho comparison
    data["render"].update(rgb_samples=8, rho_samples=1024)
    data["render"]["ior"] = [1.45, 1.60]   # each instance draws its glass: the crosscheck reads it per instance
    p = tmp / "tiny.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "matting_render.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, **kw)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ds")
    cfg = tiny_config(tmp)
    out = tmp / "tiny"
    r = cli("render", "--config", cfg, "--out", out, "--workers", "2", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"wrote {out}" in r.stdout and "device: cpu (--device cpu)" in r.stdout
    return cfg, out


def jsons(out: Path) -> dict:
    d = {p.relative_to(out).as_posix(): json.loads(p.read_text()) for p in out.rglob("*.json")
         if ".parts" not in p.parts and p.name != "render_config.json"}
    return d


@pytest.mark.blender
def test_bop_json_fields_and_types(dataset):
    cfg, out = dataset
    cam = json.loads((out / "camera.json").read_text())
    assert cam == {"cx": 63.5, "cy": 47.5, "depth_scale": 0.1, "fx": 120.0, "fy": 120.0, "height": 96, "width": 128}
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert set(info) == {"1", "2"}
    assert all(o["ior"] == [1.45, 1.60] for o in yaml.safe_load((out / "models" / "objects.yaml").read_text())
               .values())
    iors = []
    for split in SPLITS:
        d = out / split / "000000"
        gt = json.loads((d / "scene_gt.json").read_text())
        gi = json.loads((d / "scene_gt_info.json").read_text())
        sc = json.loads((d / "scene_camera.json").read_text())
        rfa = json.loads((d / "scene_rfa.json").read_text())
        assert list(gt) == list(gi) == list(sc) == list(rfa) == ["0", "1"]
        for im in gt:
            assert sc[im]["cam_K"] == [120.0, 0.0, 63.5, 0.0, 120.0, 47.5, 0.0, 0.0, 1.0]
            assert sc[im]["depth_scale"] == 0.1
            for g, i, r in zip(gt[im], gi[im], rfa[im]):
                assert set(g) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
                assert len(g["cam_R_m2c"]) == 9 and len(g["cam_t_m2c"]) == 3 and g["obj_id"] in (1, 2)
                assert all(isinstance(x, float) for x in g["cam_R_m2c"] + g["cam_t_m2c"])
                R = np.array(g["cam_R_m2c"]).reshape(3, 3)
                assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
                assert set(i) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                                  "visib_fract"}
                assert all(isinstance(x, int) for x in i["bbox_obj"] + i["bbox_visib"])
                assert all(isinstance(i[k], int) for k in ("px_count_all", "px_count_valid", "px_count_visib"))
                assert isinstance(i["visib_fract"], float) and 0 <= i["visib_fract"] <= 1
                assert {"obj_id", "screen_depth_mm", "ior", "code", "renderer", "valid_px"} <= set(r)
                assert r["obj_id"] == g["obj_id"] and 1.45 <= r["ior"] <= 1.60
                iors.append(r["ior"])
                assert r["screen_depth_mm"] > g["cam_t_m2c"][2]
                assert r["code"]["subpixel"] == 4 and r["renderer"]["engine"] == "CYCLES"
                assert r["renderer"]["device"] == "cpu"     # --device, recorded per instance
    assert len(set(iors)) == len(iors) >= 4          # drawn per instance
    targets = json.loads((out / "test_targets_bop19.json").read_text())
    assert {t["im_id"] for t in targets} == {0, 1}
    assert all(set(t) == {"im_id", "obj_id", "inst_count", "scene_id"} for t in targets)


@pytest.mark.blender
def test_coco_annotations_decode_to_the_visible_masks(dataset):
    """Every split's scene_gt_coco.json: pycocotools reads it and each annotation is its mask_visib/ exactly."""
    from test_coco import check_coco_file

    _, out = dataset
    assert all(check_coco_file(out, out / split / "000000") > 0 for split in SPLITS)


@pytest.mark.blender
def test_maps_agree_with_gt_info(dataset):
    _, out = dataset
    for split in SPLITS:
        d = out / split / "000000"
        gt = json.loads((d / "scene_gt.json").read_text())
        gi = json.loads((d / "scene_gt_info.json").read_text())
        K = np.array(json.loads((d / "scene_camera.json").read_text())["0"]["cam_K"]).reshape(3, 3)
        for im in gt:
            rgb = read_image(d / "rgb" / f"{int(im):06d}.png")
            assert rgb.shape == (96, 128, 3) and rgb.dtype == np.uint8
            depth = read_image(d / "depth" / f"{int(im):06d}.png")
            assert depth.dtype == np.uint16
            for k, (g, i) in enumerate(zip(gt[im], gi[im])):
                n = f"{int(im):06d}_{k:06d}"
                mask = read_image(d / "mask" / f"{n}.png")
                visib = read_image(d / "mask_visib" / f"{n}.png")
                assert set(np.unique(mask)) <= {0, 255} and mask.dtype == np.uint8
                m, v = mask > 0, visib > 0
                assert v.sum() == i["px_count_visib"] and i["px_count_all"] >= m.sum() > 100
                ys, xs = np.nonzero(v)
                assert i["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                if not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()):   # not truncated
                    ys, xs = np.nonzero(m)
                    assert i["px_count_all"] == m.sum()
                    assert i["bbox_obj"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                assert (depth[v] > 0).all()
                R, t = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"])
                # xyz: the model point seen at each pixel projects back onto that pixel's centre
                xyz = read_exr(d / "xyz" / f"{n}.exr")
                X = np.stack([xyz["R"], xyz["G"], xyz["B"]], -1)[m] @ R.T + t
                uv = X @ K.T
                uv = uv[:, :2] / uv[:, 2:]
                vv, uu = np.nonzero(m)
                assert np.abs(uv - np.stack([uu, vv], -1)).max() < 0.02
                # depth is the z of that first hit (0.1 mm steps)
                assert np.abs(depth[m & v] * 0.1 - X[v[m], 2]).max() <= 0.051
                flow, valid = read_flow_exr(d / "flow" / f"{n}.exr")
                rho = read_gray_exr(d / "rho" / f"{n}.exr")
                assert (flow[~valid] == 0).all() and (flow[~m] == 0).all() and (rho[~m] == 1).all()
                assert 0 <= rho.min() and rho.max() <= 1
                assert (valid & m).sum() > 0.5 * m.sum()
                rfa = json.loads((d / "scene_rfa.json").read_text())[im][k]
                assert rfa["valid_px"] == int((valid & m).sum())


@pytest.mark.blender
def test_exrs_open_in_opencv(dataset):
    _, out = dataset
    code = ("import cv2, glob, sys\n"
            "fs = glob.glob(sys.argv[1] + '/*/000000/*/*.exr')\n"
            "assert len(fs) == 3 * 4, len(fs)\n"
            "for f in fs:\n"
            "    a = cv2.imread(f, cv2.IMREAD_UNCHANGED)\n"
            "    assert a is not None and a.dtype.name == 'float32' and a.shape[:2] == (96, 128), f\n"
            "print('ok', len(fs))\n")
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True,
                       env=dict(os.environ, OPENCV_IO_ENABLE_OPENEXR="1"))
    assert r.returncode == 0 and r.stdout.startswith("ok 12"), r.stderr


@pytest.mark.blender
def test_dataset_files_are_readable_by_others_as_the_umask_allows(dataset):
    """Atomic writes go through mkstemp (owner-only files); a shared dataset must come out with the usual modes."""
    _, out = dataset
    umask = os.umask(0)
    os.umask(umask)
    assert {p.stat().st_mode & 0o777 for p in out.rglob("*") if p.is_file()} == {0o666 & ~umask}


@pytest.mark.blender
def test_killed_run_resumes_to_identical_dataset(dataset, tmp_path):
    """Kill a second run after its first finished image; --resume completes it; every JSON equals the first run's
    (determinism) and no file is missing, duplicated or left half-written."""
    cfg, ref = dataset
    out = tmp_path / "again"
    sys_tmp = tmp_path / "system_temp"   # the kill must leave nothing in the system's temp folder either
    sys_tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "matting_render.cli", "render", "--config", str(cfg), "--out",
                             str(out), "--chunk", "1", "--device", "cpu"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True, env=dict(os.environ, TMPDIR=str(sys_tmp)))
    deadline = time.time() + 60
    while time.time() < deadline and not list(out.glob("*/000000/.parts/[0-9]*.json")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(out.glob("*/000000/.parts/[0-9]*.json")))
    assert 1 <= done < 4
    assert not list(sys_tmp.iterdir())
    r = cli("render", "--config", cfg, "--out", out, "--resume", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"rendered {4 - done} images" in r.stdout
    assert jsons(out) == jsons(ref)
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    ref_files = sorted(p.relative_to(ref).as_posix() for p in ref.rglob("*") if p.is_file())
    assert files == ref_files
    assert not [f for f in files if Path(f).name.startswith(".") and ".parts" not in f and f != ".lock"]
    assert not (out / ".work").exists()
    for f in files:
        if f.endswith(".exr"):
            read_exr(out / f)   # raises on truncated files


@pytest.mark.parametrize("cu", [31.5, 0.5, -10.5, 70.5])
def test_truncated_object_counts_its_whole_silhouette(cu):
    """px_count_all and bbox_obj include the part beyond the frame (BOP's enlarged render): a 40x40 px square
    plate facing the camera, centred at column cu of a 64x48 image, edges between pixel centres."""
    import trimesh

    from matting_render.dataset.instance_files import amodal_extent
    from matting_render.depth_render import render_depth

    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    plate = trimesh.creation.box(extents=[200, 200, 1])      # 40 px at 500 mm
    R, t = np.eye(3), np.array([(cu - 31.5) * 5.0, 0.0, 500.0])
    inside = render_depth(plate, R, t, K, 64, 48) > 0        # what Blender's amodal mask holds
    n, box = amodal_extent(inside, K, R, t, plate)
    assert n == 1600
    assert box == [int(cu - 19.5), 4, 39, 39]
    assert inside.sum() == 40 * 40 - 40 * max(0, int(-(cu - 19.5))) - 40 * max(0, int(cu + 20.5 - 64))


def test_scene_json_rebuild_waits_for_a_shard_holding_the_lock(tmp_path):
    """Two shards finishing together: the rebuild that waits for the lock sees the record the other shard wrote
    meanwhile, so the scene JSONs that land last are complete."""
    from matting_render.config import load_config
    from matting_render.dataset.work import Task, part_path, scene_json_lock
    from matting_render.dataset.writer import write_scene_jsons
    from matting_render.io import write_json, write_png

    cfg = load_config(REPO / "configs" / "datasets" / "demo.yaml")
    write_json(tmp_path / "camera.json", {"width": 8, "height": 6})
    write_json(tmp_path / "models" / "models_info.json", {"1": {"diameter": 10.0}})

    def record(im_id):      # an image as a shard leaves it: its masks, then its record
        mask = np.zeros((6, 8), np.uint8)
        mask[1:4, 2:5] = 255
        for kind in ("mask", "mask_visib"):
            write_png(tmp_path / "test" / "000000" / kind / f"{im_id:06d}_000000.png", mask, rgb=False)
        write_json(part_path(tmp_path, Task("test", im_id)), {
            "im_id": im_id, "scene_gt": [{"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(),
                                          "cam_t_m2c": [0.0, 0.0, 100.0]}],
            "scene_gt_info": [{"visib_fract": 1.0}], "scene_rfa": [{}],
            "scene_camera": {"cam_K": [10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0]}})

    record(0)
    with scene_json_lock(tmp_path):
        waiting = threading.Thread(target=write_scene_jsons, args=(tmp_path, cfg))
        waiting.start()
        time.sleep(0.5)
        assert waiting.is_alive()     # blocked by the other shard's lock
        record(1)                     # the other shard's last image, written before it let go
    waiting.join(10)
    assert not waiting.is_alive()
    assert set(json.loads((tmp_path / "test" / "000000" / "scene_gt.json").read_text())) == {"0", "1"}
    coco = json.loads((tmp_path / "test" / "000000" / "scene_gt_coco.json").read_text())
    assert [a["image_id"] for a in coco["annotations"]] == [0, 1]
    assert [t["im_id"] for t in json.loads((tmp_path / "test_targets_bop19.json").read_text())] == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock", "camera.json", "models", "test",
                                                          "test_targets_bop19.json"]   # filelock's


@pytest.mark.parametrize("edit,needle", [
    (lambda d, tmp: d["scene"].update(colour=1), "unknown key 'colour'"),
    (lambda d, tmp: d.update(objects=[{"name": "bottle_0", "file": "missing.ply"}]), "not found"),
    (lambda d, tmp: d.update(objects=[{"name": "open_0", "file": str(tmp / "open.ply")}]), "not watertight"),
])
def test_bad_config_one_line_exit_2(tmp_path, edit, needle):
    import trimesh
    box = trimesh.creation.box(extents=[10, 10, 10])
    trimesh.Trimesh(box.vertices, box.faces[:-1]).export(tmp_path / "open.ply")
    data = yaml.safe_load((REPO / "configs" / "datasets" / "demo.yaml").read_text())
    edit(data, tmp_path)
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(data))
    res = CliRunner().invoke(main, ["render", "--config", str(cfg), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0]
    assert not list((tmp_path / "o").rglob("*.png"))


@pytest.mark.blender
def test_validate_matte_explains_refraction(dataset, tmp_path):
    """The dataset's matte composited over an image matches Blender's render of the object in front of that image
    (real refraction), inside the object's box. On a white screen only rho and the mask matter: near exact. On a
    smooth photo-like image the single-flow model (TOM-Net's equation) misplaces the light of paths with internal
    reflections (about 15 % of it for a mug), which bounds the PSNR."""
    from matting_render.io import write_png
    from matting_render.tools.composite import validate

    write_png(tmp_path / "white.png", np.full((96, 128, 3), 255, np.uint8))
    rows = validate(dataset[1], tmp_path / "white.png", max_instances=2, rho_samples=512)
    assert len(rows) == 2
    assert np.mean([r["psnr_box"] for r in rows]) >= 38.0, rows

    yy, xx = np.mgrid[0:96, 0:128] / 96.0
    img = np.stack([0.5 + 0.4 * np.sin(6 * xx + 1), 0.5 + 0.4 * np.sin(5 * yy), 0.5 + 0.3 * np.cos(4 * (xx + yy))], -1)
    write_png(tmp_path / "bg.png", (img * 255 + 0.5).astype(np.uint8))
    # the command line: --device auto on a machine without a GPU is the CPU; --quiet leaves the summary lines only
    res = CliRunner().invoke(main, ["validate", str(dataset[1]), "--background", str(tmp_path / "bg.png"),
                                    "--max-instances", "2", "--rho-samples", "512",
                                    "--report", str(tmp_path / "v.json"), "--quiet"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert "it/s" not in res.output and len(lines) == 4 and lines[0].startswith("device: cpu"), res.output
    rows = json.loads((tmp_path / "v.json").read_text())["instances"]
    assert np.mean([r["psnr_box"] for r in rows]) >= 24.0, rows
    assert min(r["ssim_box"] for r in rows) > 0.8, rows


@pytest.mark.blender
@pytest.mark.mitsuba
def test_crosscheck_passes_on_the_rendered_dataset(dataset, tmp_path):
    """Mitsuba 3, from the dataset files alone, agrees with the Blender matte with the stock judgement (every
    instance and the pooled numbers; rho by its bias and against its sample noise)."""
    _, out = dataset
    r = subprocess.run([sys.executable, "-m", "matting_render.cli", "crosscheck", str(out),
                        "--report", str(tmp_path / "xc.json")], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    rep = json.loads((tmp_path / "xc.json").read_text())
    o = rep["overall"]
    assert o["epe_median"] <= 0.25 and o["epe_p95"] <= 1.0 and o["mask_iou"] >= 0.99
    assert abs(o["rho_bias"]) <= 0.005 and o["rho_mae_inliers"] <= 1.25 * o["rho_mae_expected"] + 0.001


@pytest.mark.blender
def test_depth_renderer_matches_blender_depth(dataset):
    """reflow6d's CPU z-buffer (used by VSD) against Blender's first-hit depth of the same poses."""
    import trimesh

    from matting_render.depth_render import render_depth
    _, out = dataset
    d = out / "test" / "000000"
    gt = json.loads((d / "scene_gt.json").read_text())
    cams = json.loads((d / "scene_camera.json").read_text())
    for im_id, insts in gt.items():
        depth = read_image(d / "depth" / f"{int(im_id):06d}.png").astype(np.float64) * cams[im_id]["depth_scale"]
        ours = np.zeros_like(depth)
        for g in insts:
            mesh = trimesh.load(out / "models" / f"obj_{g['obj_id']:06d}.ply", process=False)
            z = render_depth(mesh, np.reshape(g["cam_R_m2c"], (3, 3)), g["cam_t_m2c"],
                             np.reshape(cams[im_id]["cam_K"], (3, 3)), depth.shape[1], depth.shape[0])
            ours = np.where((z > 0) & ((ours == 0) | (z < ours)), z, ours)
        both = (depth > 0) & (ours > 0)
        assert ((depth > 0) ^ (ours > 0)).sum() <= 0.02 * both.sum(), "silhouettes agree"
        err = np.abs(depth - ours)[both]
        assert np.median(err) < 0.2 and np.percentile(err, 99) < 2.0   # mm (depth PNG steps are 0.1 mm)
