"""BOP evaluation on a tiny hand-made BOP folder: GT as estimate, known perturbations, results CSV, the CLI."""
import json
import math
import sys
import types

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from matting_render.depth_render import render_depth
from matting_render.errors import InputError
from matting_render.geometry import rotation_about
from matting_render.io import write_json, write_png
from reflow6d import metrics as M
from reflow6d.bop_results import read_results, results_filename, write_results
from reflow6d.boxes import load_detections
from reflow6d.commands import evaluate_cmd
from reflow6d.report import markdown_table
from reflow6d.scoring import evaluate_estimates

W, H = 160, 120
K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


def rot(axis, deg):
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def model_info(mesh, syms=None):
    lo, hi = mesh.bounds
    info = {"diameter": float(max(np.linalg.norm(mesh.vertices - v, axis=1).max() for v in mesh.vertices)),
            "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
            "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}
    info.update(syms or {})
    return {k: float(v) if isinstance(v, (float, np.floating)) else v for k, v in info.items()}


# Image id -> instances (obj_id, R, t); obj 1 a box, obj 2 a cylinder symmetric about its z axis.
SCENE = {
    0: [(1, rot([1, 0, 0], 30), [-30.0, 0.0, 400.0]), (2, rot([1, 1, 0], 40), [35.0, 5.0, 420.0])],
    1: [(1, rot([0, 1, 1], 70), [0.0, -10.0, 380.0])],
    2: [(1, rot([0, 0, 1], 10), [-40.0, 10.0, 450.0]), (1, rot([1, 0, 1], 60), [40.0, -10.0, 430.0])],
}


@pytest.fixture(scope="module")
def bop(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_bop")
    meshes = {1: trimesh.creation.box(extents=[40, 30, 20]),
              2: trimesh.creation.cylinder(radius=15, height=40, sections=48)}
    infos = {1: model_info(meshes[1]),
             2: model_info(meshes[2], {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})}
    (root / "models").mkdir()
    for o, m in meshes.items():
        m.export(root / "models" / f"obj_{o:06d}.ply")
    write_json(root / "models" / "models_info.json", {str(k): v for k, v in infos.items()})
    write_json(root / "camera.json", {"cx": 79.5, "cy": 59.5, "fx": 200.0, "fy": 200.0, "width": W, "height": H,
                                      "depth_scale": 0.1})
    sd = root / "test" / "000000"
    scene_gt, scene_cam, scene_info, targets = {}, {}, {}, []
    for im_id, insts in SCENE.items():
        depths = [render_depth(meshes[o], R, t, K, W, H) for o, R, t in insts]
        scene = np.min([np.where(d > 0, d, np.inf) for d in depths], axis=0)
        scene[np.isinf(scene)] = 0
        write_png(sd / "depth" / f"{im_id:06d}.png", np.round(scene / 0.1).astype(np.uint16))
        write_png(sd / "rgb" / f"{im_id:06d}.png", np.full((H, W, 3), 100 + im_id, np.uint8))
        scene_gt[str(im_id)] = [{"obj_id": o, "cam_R_m2c": np.ravel(R).tolist(), "cam_t_m2c": list(t)}
                                for o, R, t in insts]
        scene_cam[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
        infos_im = []
        for d in depths:
            vis = (d > 0) & (d <= scene + 1e-6)
            ys, xs = np.nonzero(vis)
            infos_im.append({"px_count_all": int((d > 0).sum()), "px_count_visib": int(vis.sum()),
                             "visib_fract": float(vis.sum() / (d > 0).sum()),
                             "bbox_visib": [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()),
                                            int(ys.max() - ys.min())]})
        scene_info[str(im_id)] = infos_im
        counts = {}
        for o, _, _ in insts:
            counts[o] = counts.get(o, 0) + 1
        targets += [{"scene_id": 0, "im_id": im_id, "obj_id": o, "inst_count": c} for o, c in counts.items()]
    write_json(sd / "scene_gt.json", scene_gt)
    write_json(sd / "scene_camera.json", scene_cam)
    write_json(sd / "scene_gt_info.json", scene_info)
    write_json(root / "test_targets_bop19.json", targets)
    return root, infos


def gt_estimates(score=1.0):
    return [{"scene_id": 0, "im_id": im, "obj_id": o, "score": score, "R": R, "t": np.asarray(t), "time": 0.1}
            for im, insts in SCENE.items() for o, R, t in insts]


N_TARGETS = sum(len(v) for v in SCENE.values())   # 5 instances, all visible


def test_gt_as_estimate_gives_recall_and_ar_one(bop):
    root, _ = bop
    r = evaluate_estimates(root, "test", gt_estimates(), progress=False)
    assert r["n_targets"] == N_TARGETS and r["n_missing"] == 0
    for key in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
        assert r[key] == 1.0
    assert r["ADD(-S)"] == {"0.02": 1.0, "0.05": 1.0, "0.1": 1.0}
    for key in ("re_deg", "te_mm", "tz_mm", "keypoint_mae_px"):
        assert r[key]["max"] == pytest.approx(0.0, abs=1e-4) and r[key]["n"] == N_TARGETS
    assert set(r["per_object"]) == {"1", "2"} and r["per_object"]["2"]["AR"] == 1.0
    assert all(v == 1.0 for c in r["recall_curves"]["vsd"].values() for v in c.values())
    md = markdown_table(r, {1: "box"})
    assert "| 1 box | 4 | 100.0 |" in md and "all (pooled)" in md


def test_translation_offset_known_recalls(bop):
    root, infos = bop
    ests = gt_estimates()
    d = infos[1]["diameter"]
    ests[2]["t"] = ests[2]["t"] + [0.27 * d, 0, 0]     # image 1, the box: 0.27 d along x
    r = evaluate_estimates(root, "test", ests, vsd=False, progress=False)
    n = N_TARGETS
    # ADD = MSSD = 0.27 d: wrong at 0.02..0.25 d, right at 0.3..0.5 d (5 of 10 MSSD thresholds).
    assert r["ADD(-S)"]["0.1"] == pytest.approx((n - 1) / n)
    assert r["AR_MSSD"] == pytest.approx((n - 1 + 0.5) / n)
    assert r["per_object"]["1"]["AR_MSSD"] == pytest.approx((3 + 0.5) / 4)
    assert r["per_object"]["2"]["AR_MSSD"] == 1.0
    assert r["AR_VSD"] is None and r["AR"] is None
    assert r["te_mm"]["max"] == pytest.approx(0.27 * d)
    assert r["tz_mm"]["max"] == pytest.approx(0.0, abs=1e-9)   # the offset is lateral
    ests[2]["t"] = ests[2]["t"] + [0, 0, 0.1 * d]
    assert evaluate_estimates(root, "test", ests, vsd=False, progress=False)["tz_mm"]["max"] == pytest.approx(0.1 * d)


def test_spin_about_symmetry_axis_is_free_for_mssd_not_for_add(bop):
    root, _ = bop
    ests = gt_estimates()
    ests[1]["R"] = ests[1]["R"] @ rotation_about([0, 0, 1], 45 * 2 * np.pi / 315)   # cylinder, sampled angle
    r = evaluate_estimates(root, "test", ests, vsd=False, progress=False)
    o2 = r["per_object"]["2"]
    assert o2["AR_MSSD"] == 1.0 and o2["AR_MSPD"] == 1.0 and o2["ADD(-S)"]["0.02"] == 1.0   # ADI for symmetric
    assert o2["ADD"]["0.02"] == 0.0                                      # plain ADD sees the spin
    assert o2["re_deg"]["max"] == pytest.approx(45 * 360 / 315, abs=1e-6)


def test_mspd_scaled_by_640_over_width(bop):
    root, _ = bop
    ests = gt_estimates()
    R, t = ests[2]["R"], np.asarray(ests[2]["t"])
    pts = trimesh.load(root / "models" / "obj_000001.ply").vertices
    zmin = (pts @ R.T + t)[:, 2].min()
    ests[2]["t"] = t + [2.0 * zmin / K[0, 0], 0, 0]     # nearest vertex moves by exactly 2 px, the others less
    raw = M.mspd(R, ests[2]["t"], R, t, K, pts, [{"R": np.eye(3), "t": np.zeros((3, 1))}])
    assert raw == pytest.approx(2.0)
    r = evaluate_estimates(root, "test", ests, vsd=False, progress=False)
    # Scaled: 2 px * 640 / 160 = 8 px, wrong at 5 px only: 9 of 10 thresholds (unscaled it would be 10 of 10).
    assert r["AR_MSPD"] == pytest.approx((N_TARGETS - 1 + 0.9) / N_TARGETS)


def test_scores_pick_the_estimate_and_missing_targets_count(bop):
    root, infos = bop
    ests = gt_estimates()
    bad = dict(ests[2], t=ests[2]["t"] + [0.6 * infos[1]["diameter"], 0, 0], score=0.9)
    good = dict(ests[2], score=0.5)
    # Only inst_count (= 1) estimates are kept, the highest score first: the bad one is evaluated.
    r = evaluate_estimates(root, "test", ests[:2] + [bad, good] + ests[3:], vsd=False, progress=False)
    assert r["AR_MSSD"] == pytest.approx((N_TARGETS - 1) / N_TARGETS)
    r = evaluate_estimates(root, "test", ests[:2] + [dict(bad, score=0.1), dict(good, score=0.8)] + ests[3:],
                           vsd=False, progress=False)
    assert r["AR_MSSD"] == 1.0
    r = evaluate_estimates(root, "test", ests[:4], vsd=False, progress=False)     # drop one of image 2
    assert r["n_missing"] == 1 and r["AR_MSSD"] == pytest.approx((N_TARGETS - 1) / N_TARGETS)


def test_vsd_sees_a_depth_offset(bop):
    root, infos = bop
    ests = gt_estimates()
    ests[2]["t"] = ests[2]["t"] + [0, 0, 0.12 * infos[1]["diameter"]]
    r = evaluate_estimates(root, "test", ests, progress=False)
    assert r["AR_VSD"] < 1.0 and r["per_object"]["2"]["AR_VSD"] == 1.0
    assert r["AR"] == pytest.approx(np.mean([r["AR_VSD"], r["AR_MSSD"], r["AR_MSPD"]]))


def test_results_csv_round_trip_exact(tmp_path):
    rng = np.random.default_rng(1)
    res = [{"scene_id": 3, "im_id": i, "obj_id": 7, "score": float(rng.random()),
            "R": Rotation.random(random_state=rng).as_matrix(), "t": rng.normal(size=3) * 300,
            "time": float(rng.random())} for i in range(5)]
    name = results_filename("reflow6d_full", "tod", "test")
    assert name == "reflow6d-full_tod-test.csv"
    p = write_results(tmp_path / name, res)
    back = read_results(p)
    assert p.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(back) == 5
    for a, b in zip(res, back):
        assert (a["scene_id"], a["im_id"], a["obj_id"]) == (b["scene_id"], b["im_id"], b["obj_id"])
        assert a["score"] == b["score"] and a["time"] == b["time"]
        assert np.array_equal(a["R"], b["R"]) and np.array_equal(a["t"], b["t"])
    (tmp_path / "bad.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0,0 0 0\n")
    with pytest.raises(InputError, match="line 2"):
        read_results(tmp_path / "bad.csv")


def test_bad_input_names_the_file(bop, tmp_path):
    with pytest.raises(InputError, match="split folder not found"):
        evaluate_estimates(tmp_path, "test", [], progress=False)
    (tmp_path / "det.json").write_text(json.dumps([{"image_id": 0}]))
    with pytest.raises(InputError, match="det.json"):
        load_detections(tmp_path / "det.json")


class OraclePredictor:
    """Stands in for reflow6d.infer.Predictor in the CLI test: returns the GT pose of the box it is given.

    Each test image is filled with grey 100 + im_id, so the oracle knows the image; in it, the instance of the
    object whose projected centre is nearest the box centre."""
    obj_ids = (1, 2)

    @classmethod
    def from_checkpoint(cls, path, device="cpu", runtime="torch"):
        return cls()

    def check_objects(self, infos, models_info_path, names=None, names_path=None):
        """The real check is tested with real checkpoints below; the oracle was trained on anything."""

    @staticmethod
    def _box_dist(K_, inst, box, obj_id):
        x, y, w, h = box
        u, v = (K_ @ np.asarray(inst[2]))[:2] / inst[2][2]
        return math.hypot(u - x - w / 2, v - y - h / 2) if inst[0] == obj_id else np.inf

    def predict(self, rgb, K_, boxes, obj_ids):
        insts = SCENE[int(rgb[0, 0, 0]) - 100]
        out = []
        for box, o in zip(boxes, obj_ids):
            _, R, t = min(insts, key=lambda inst, box=box, o=o: self._box_dist(K_, inst, box, o))
            out.append({"R": R, "t": np.asarray(t), "score": 0.7, "time": 0.01, "maps": {}})
        return out


def test_evaluate_command_writes_everything(bop, tmp_path, monkeypatch):
    root, _ = bop
    infer = types.ModuleType("reflow6d.infer")
    infer.Predictor = OraclePredictor
    monkeypatch.setitem(sys.modules, "reflow6d.infer", infer)
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"x")
    out = tmp_path / "eval"
    res = CliRunner().invoke(evaluate_cmd, ["--data", str(root), "--checkpoint", str(ckpt), "--out", str(out),
                                            "--method", "oracle"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_targets"] == N_TARGETS and m["n_estimates"] == N_TARGETS
    assert m["AR_MSSD"] == 1.0 and m["AR"] == 1.0
    csv = out / f"oracle_{root.name.replace('_', '')}-test.csv"
    assert len(read_results(csv)) == N_TARGETS
    assert sorted(p.name for p in (out / "overlays").iterdir()) == [f"000000_{i:06d}.png" for i in SCENE]
    assert (out / "metrics.md").read_text().startswith("BOP evaluation")
    assert "wrote" in res.output


@pytest.fixture
def oracle(monkeypatch):
    infer = types.ModuleType("reflow6d.infer")
    infer.Predictor = OraclePredictor
    monkeypatch.setitem(sys.modules, "reflow6d.infer", infer)


def _gt_detections(root):
    info = json.loads((root / "test" / "000000" / "scene_gt_info.json").read_text())
    gt = json.loads((root / "test" / "000000" / "scene_gt.json").read_text())
    return [{"scene_id": 0, "image_id": int(im), "category_id": g["obj_id"], "bbox": inf["bbox_visib"],
             "score": 0.5 + 0.1 * i, "time": 0.0}
            for im in gt for i, (g, inf) in enumerate(zip(gt[im], info[im]))]


def test_evaluate_command_on_detections(bop, tmp_path, oracle):
    root, _ = bop
    dets = _gt_detections(root)
    det_path = tmp_path / "det.json"
    det_path.write_text(json.dumps(dets))
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"x")
    out = tmp_path / "eval"
    res = CliRunner().invoke(evaluate_cmd, ["--data", str(root), "--checkpoint", str(ckpt), "--out", str(out),
                                            "--detections", str(det_path), "--no-vsd", "--overlays", "1"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["AR_MSSD"] == 1.0 and m["AR"] is None
    assert m["boxes"]["source"] == "detections" and m["boxes"]["file"] == str(det_path)
    back = read_results(next(out.glob("*.csv")))
    assert sorted(r["score"] for r in back) == sorted(d["score"] for d in dets)    # detection scores kept
    assert len(list((out / "overlays").iterdir())) == 1


def test_predict_command(bop, tmp_path, oracle):
    from reflow6d.commands import predict_cmd

    root, _ = bop
    sd = root / "test" / "000000"
    box = json.loads((sd / "scene_gt_info.json").read_text())["1"][0]["bbox_visib"]
    cam = tmp_path / "K.json"
    cam.write_text(json.dumps({"cam_K": K.ravel().tolist()}))
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"x")
    out = tmp_path / "pred"
    args = ["--checkpoint", str(ckpt), "--image", str(sd / "rgb" / "000001.png"), "--camera", str(cam),
            "--bbox", ",".join(map(str, box)), "--obj", "1", "--models-info", str(root / "models" / "models_info.json"),
            "--out", str(out)]
    res = CliRunner().invoke(predict_cmd, args)
    assert res.exit_code == 0, res.output
    poses = json.loads((out / "poses.json").read_text())["poses"]
    assert len(poses) == 1 and poses[0]["obj_id"] == 1
    np.testing.assert_allclose(np.reshape(poses[0]["R"], (3, 3)), SCENE[1][0][1])
    np.testing.assert_allclose(poses[0]["t"], SCENE[1][0][2])
    assert (out / "overlay.png").is_file()
    # BOP camera.json works too; a bad box is one clear error.
    res = CliRunner().invoke(predict_cmd, args[:5] + [str(root / "camera.json")] + args[6:])
    assert res.exit_code == 0, res.output
    from reflow6d.cli import main

    bad = args[:7] + ["0,0,-3,4"] + args[8:]
    res = CliRunner().invoke(main, ["predict"] + bad)
    assert res.exit_code == 2 and "--bbox" in res.output


def test_evaluate_checkpoint_with_the_real_predictor(bop, tmp_path):
    """End to end through reflow6d.infer with an untrained network: every file is written, numbers are valid."""
    from reflow6d.checkpoint import save_checkpoint
    from reflow6d.evaluate import evaluate_checkpoint
    from reflow6d.model import ReFlow6D
    from reflow6d.train import load_config

    root, _ = bop
    cfg = load_config("configs/train/reflow6d.yaml", ["data.input_res=64", "model.head_channels=32"])
    ckpt = tmp_path / "untrained.pt"
    save_checkpoint(ckpt, ReFlow6D(cfg.model, cfg.data.input_res, n_objects=2), cfg, [1, 2], 0)
    m, paths = evaluate_checkpoint(root, "test", ckpt, tmp_path / "eval", vsd=True, progress=False)
    assert m["n_estimates"] == N_TARGETS and m["n_targets"] == N_TARGETS
    for key in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
        assert 0.0 <= m[key] <= 1.0
    assert len(read_results(paths["csv"])) == N_TARGETS and len(paths["overlays"]) == len(SCENE)
    assert json.loads(paths["metrics_json"].read_text())["checkpoint"] == str(ckpt)


# ------------------------------------------------------------------------------------------------- boxes
def test_clip_box_and_iou():
    from reflow6d.boxes import box_iou, clip_box

    assert clip_box([10, 20, 30, 40], W, H) == [10, 20, 30, 40]
    assert clip_box([-5, 100, 20, 40], W, H) == [0, 100, 15, 20]
    assert clip_box([500, 400, 30, 30], W, H) is None and clip_box([-30, 0, 30, 10], W, H) is None
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0


def test_jitter_box_follows_its_definition():
    from reflow6d.boxes import box_draws, jitter_box

    box = [10.0, 20.0, 41.0, 31.0]
    assert jitter_box(box, 0.0, box_draws(0, 0, 0, 0)) == box
    z = np.array([box_draws(seed, 0, 1, 2) for seed in range(4000)])
    j = np.array([jitter_box(box, 0.1, zi) for zi in z])
    centre = j[:, :2] + (j[:, 2:] - 1) / 2
    shift = (centre - [30.0, 35.0]) / [41.0, 31.0]                  # box centre x + (w - 1) / 2
    scale = np.log(j[:, 2:] / [41.0, 31.0])
    np.testing.assert_allclose(shift, 0.1 * z[:, :2], atol=1e-12)   # exactly the documented jitter
    np.testing.assert_allclose(scale, 0.1 * z[:, 2:], atol=1e-12)
    assert np.allclose(z.std(0), 1.0, atol=0.05) and np.allclose(z.mean(0), 0.0, atol=0.05)


def _targets(root):
    from matting_render import bop as B
    from reflow6d.scoring import load_targets

    scenes = B.read_split(root, "test")
    return scenes, load_targets(root, "test", scenes)[0]


def test_target_boxes_noise_zero_is_gt_and_noise_is_seeded(bop):
    from reflow6d.boxes import target_boxes

    root, _ = bop
    scenes, targets = _targets(root)
    info = json.loads((root / "test" / "000000" / "scene_gt_info.json").read_text())
    gt_jobs, rec = target_boxes(root, scenes, targets, {1, 2})
    assert gt_jobs == {(0, int(im)): [(g["obj_id"], [float(v) for v in i["bbox_visib"]], None)
                                      for g, i in zip(SCENE_GT(root)[im], info[im])] for im in info}
    assert rec == {"source": "gt", "description": "GT visible boxes (scene_gt_info bbox_visib)", "noise": 0.0,
                   "seed": None, "n_boxes": N_TARGETS, "n_dropped": 0, "mean_iou_with_gt": 1.0}
    assert target_boxes(root, scenes, targets, {1, 2}, noise=0.0, seed=7) == (gt_jobs, rec)
    a = target_boxes(root, scenes, targets, {1, 2}, noise=0.1, seed=3)
    assert a == target_boxes(root, scenes, targets, {1, 2}, noise=0.1, seed=3)       # deterministic
    assert a[0] != gt_jobs and a[0] != target_boxes(root, scenes, targets, {1, 2}, noise=0.1, seed=4)[0]
    assert a[1]["source"] == "gt_noisy" and a[1]["noise"] == 0.1 and a[1]["seed"] == 3
    assert 0.3 < a[1]["mean_iou_with_gt"] < 1.0 and a[1]["n_boxes"] + a[1]["n_dropped"] == N_TARGETS
    for jobs in a[0].values():
        for _, (x, y, w, h), _ in jobs:
            assert x >= 0 and y >= 0 and x + w <= W and y + h <= H and w > 0 and h > 0
    only1, _ = target_boxes(root, scenes, targets, {1}, noise=0.1, seed=3)           # unknown objects: no boxes
    assert {o for jobs in only1.values() for o, _, _ in jobs} == {1}


def SCENE_GT(root):
    return json.loads((root / "test" / "000000" / "scene_gt.json").read_text())


def _one_error_line(res, where):
    """The command failed with exit 2 and one line `error: WHERE...`."""
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith(f"error: {where}"), res.output
    return lines[0]


def test_evaluate_box_noise_settings_into_subfolders(bop, tmp_path, oracle):
    from reflow6d.cli import main

    root, _ = bop
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"x")
    base = ["evaluate", "--data", str(root), "--checkpoint", str(ckpt), "--no-vsd", "--overlays", "0"]
    res = CliRunner().invoke(main, base + ["--out", str(tmp_path / "plain")])
    assert res.exit_code == 0, res.output
    out = tmp_path / "both"
    res = CliRunner().invoke(main, base + ["--out", str(out), "--box-noise", "0", "--box-noise", "0.1",
                                           "--box-noise", "3", "--box-seed", "5"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["box_noise_0.1", "box_noise_3", "boxes.md", "gt_boxes"]
    read = lambda d: json.loads((d / "metrics.json").read_text())  # noqa: E731
    plain, gt = read(tmp_path / "plain"), read(out / "gt_boxes")
    assert gt == plain and gt["AR_MSSD"] == 1.0 and gt["boxes"]["source"] == "gt"       # noise 0 = GT boxes
    assert "Boxes: GT visible boxes (scene_gt_info bbox_visib)." in (out / "gt_boxes" / "metrics.md").read_text()
    for name, sigma in (("box_noise_0.1", 0.1), ("box_noise_3", 3.0)):
        m = read(out / name)
        b = m["boxes"]
        assert (b["source"], b["noise"], b["seed"]) == ("gt_noisy", sigma, 5)
        assert b["n_boxes"] + b["n_dropped"] == N_TARGETS and m["n_estimates"] == b["n_boxes"]
        assert m["n_missing"] >= b["n_dropped"] and 0.0 <= m["AR_MSSD"] <= 1.0
        assert f"N(0, {sigma:g})" in (out / name / "metrics.md").read_text()
    md = (out / "boxes.md").read_text()
    assert "| GT | gt_boxes/ | 5 | 0 | 1.00 |" in md and "| noise 3, seed 5 | box_noise_3/ |" in md
    one = tmp_path / "one"
    res = CliRunner().invoke(main, base + ["--out", str(one), "--box-noise", "0.1", "--box-seed", "5"])
    assert res.exit_code == 0, res.output                             # one value: OUT holds its files
    assert read(one) == read(out / "box_noise_0.1")


def test_box_noise_with_detections_is_refused(bop, tmp_path, oracle):
    from reflow6d.cli import main

    root, _ = bop
    det = tmp_path / "det.json"
    det.write_text(json.dumps(_gt_detections(root)))
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"x")
    res = CliRunner().invoke(main, ["evaluate", "--data", str(root), "--checkpoint", str(ckpt), "--out",
                                    str(tmp_path / "e"), "--detections", str(det), "--box-noise", "0.1"])
    _one_error_line(res, "--box-noise")
    assert not (tmp_path / "e").exists()


# ------------------------------------------------------------------------------------------------- checkpoints
SMALL = ["data.input_res=64", "model.head_channels=32"]


def _save(path, obj_ids=(1, 2), root=None):
    """An untrained checkpoint; with `root`, it records the objects of that dataset (as training does)."""
    from reflow6d.checkpoint import checkpoint_objects, save_checkpoint
    from reflow6d.model import ReFlow6D
    from reflow6d.train import load_config

    cfg = load_config("configs/train/reflow6d.yaml", SMALL)
    objects = checkpoint_objects(root, obj_ids) if root is not None else None
    save_checkpoint(path, ReFlow6D(cfg.model, cfg.data.input_res, n_objects=len(obj_ids)), cfg, list(obj_ids), 0,
                    objects=objects)
    return path


@pytest.fixture(scope="module")
def named(bop, tmp_path_factory):
    """A copy of the tiny dataset with objects.yaml, and a checkpoint that records its objects."""
    import shutil

    import yaml

    d = tmp_path_factory.mktemp("named")
    root = shutil.copytree(bop[0], d / "ds")
    (root / "models" / "objects.yaml").write_text(yaml.safe_dump({1: {"name": "box"}, 2: {"name": "cylinder"}}))
    return root, _save(d / "named.pt", root=root)


def _variant(named, tmp_path, edit_info=None, names=None):
    """A copy of the named dataset with its models_info edited by `edit_info(infos)` or other object names."""
    import shutil

    import yaml

    root = shutil.copytree(named[0], tmp_path / "variant")
    if edit_info:
        p = root / "models" / "models_info.json"
        infos = json.loads(p.read_text())
        edit_info(infos)
        p.write_text(json.dumps(infos))
    if names:
        (root / "models" / "objects.yaml").write_text(yaml.safe_dump({k: {"name": v} for k, v in names.items()}))
    return root


def test_checkpoint_records_its_objects_and_evaluates_on_its_dataset(named, tmp_path, capsys):
    import torch

    from reflow6d.evaluate import evaluate_checkpoint

    root, ckpt = named
    st = torch.load(ckpt, weights_only=True)
    assert st["obj_ids"] == [1, 2] and st["obj_names"] == {1: "box", 2: "cylinder"}
    assert set(st["models_info"]) == {1, 2} and len(st["models_info_sha256"]) == 64
    m, _ = evaluate_checkpoint(root, "test", ckpt, tmp_path / "eval", vsd=False, n_overlays=0, progress=False)
    assert m["n_estimates"] == N_TARGETS and 0.0 <= m["AR_MSSD"] <= 1.0
    assert "warning" not in capsys.readouterr().err
    # an object of the dataset the checkpoint was not trained on is no mismatch (one model per object)
    one = _save(tmp_path / "one.pt", (1,), root)
    m, _ = evaluate_checkpoint(root, "test", one, tmp_path / "eval1", vsd=False, n_overlays=0, progress=False)
    assert m["n_estimates"] == 4


def _drop_obj2(infos):
    del infos["2"]


def _grow_obj1(infos):
    infos["1"]["diameter"] *= 1.1


@pytest.mark.parametrize("edit, names, where, says", [
    (_drop_obj2, None, "models_info.json", "lacks object(s) [2] of checkpoint"),
    (_grow_obj1, None, "models_info.json", "obj 1: diameter"),
    (None, {1: "box", 2: "mug"}, "objects.yaml", "obj 2 is 'mug' here, 'cylinder' in checkpoint"),
])
def test_evaluate_refuses_a_dataset_whose_objects_differ(named, tmp_path, edit, names, where, says):
    from reflow6d.cli import main

    root = _variant(named, tmp_path, edit, names)
    res = CliRunner().invoke(main, ["evaluate", "--data", str(root), "--checkpoint", str(named[1]), "--out",
                                    str(tmp_path / "e"), "--no-vsd"])
    line = _one_error_line(res, root / "models" / where)
    assert says in line and str(named[1]) in line
    assert not (tmp_path / "e").exists()


def test_old_checkpoint_still_evaluates_with_one_warning(bop, tmp_path, capsys):
    from reflow6d.evaluate import evaluate_checkpoint

    ckpt = _save(tmp_path / "old.pt")
    for i in range(2):
        m, _ = evaluate_checkpoint(bop[0], "test", ckpt, tmp_path / f"e{i}", vsd=False, n_overlays=0,
                                   progress=False)
        assert m["n_estimates"] == N_TARGETS
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and f"{ckpt}: checkpoint stores no object names" in err


def test_predictor_returns_flow_in_output_map_pixels(bop):
    """The network regresses flow in output-map pixels (reflow6d.data's targets); predict returns it as it is."""
    import torch

    from reflow6d.infer import Predictor
    from reflow6d.model import ReFlow6D
    from reflow6d.train import load_config

    class FixedFlow(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, *args, **kwargs):
            out = self.net(*args, **kwargs)
            out["flow"] = torch.full_like(out["flow"], 0.25)
            return out

    cfg = load_config("configs/train/reflow6d.yaml", SMALL)
    pred = Predictor(FixedFlow(ReFlow6D(cfg.model, cfg.data.input_res)), cfg, [1])
    rgb = np.full((H, W, 3), 100, np.uint8)
    (r,) = pred.predict(rgb, K, [(40.0, 30.0, 50.0, 40.0)], [1])
    n = cfg.data.input_res // 4
    assert r["maps"]["flow"].shape == (n, n, 2) and np.all(r["maps"]["flow"] == 0.25)


# ------------------------------------------------------------------------------------------------- predict
def _predict_args(root, tmp_path, ckpt, box="20,20,40,30", models_info=True):
    cam = tmp_path / "K.json"
    cam.write_text(json.dumps({"cam_K": K.ravel().tolist()}))
    args = ["predict", "--checkpoint", str(ckpt), "--image", str(root / "test" / "000000" / "rgb" / "000001.png"),
            "--camera", str(cam), "--obj", "1", "--out", str(tmp_path / "pred")]
    if box is not None:
        args += ["--bbox", box]
    return args + (["--models-info", str(root / "models" / "models_info.json")] if models_info else [])


@pytest.mark.parametrize("box, says", [
    ("500,400,30,30", "box 500,400,30,30 lies outside the 160x120 image"),
    ("158,0,30,30", "overlaps the 160x120 image by only 2x30 px"),
    ("-29,-29,30,30", "by only 1x1 px"),
])
def test_predict_refuses_a_box_off_the_image(bop, tmp_path, oracle, box, says):
    from reflow6d.cli import main

    res = CliRunner().invoke(main, _predict_args(bop[0], tmp_path, tmp_path / "m.pt", box))
    assert says in _one_error_line(res, "--bbox")
    assert not (tmp_path / "pred").exists()


def test_predict_takes_a_box_partly_off_the_image_and_checks_detections(bop, tmp_path, oracle):
    from reflow6d.cli import main

    root = bop[0]
    res = CliRunner().invoke(main, _predict_args(root, tmp_path, tmp_path / "m.pt", "150,100,30,30"))
    assert res.exit_code == 0, res.output
    det = tmp_path / "det.json"
    det.write_text(json.dumps([{"image_id": 1, "category_id": 1, "bbox": [10, 10, 30, 30], "score": 0.9},
                               {"image_id": 1, "category_id": 1, "bbox": [-60, 10, 30, 30], "score": 0.8}]))
    res = CliRunner().invoke(main, _predict_args(root, tmp_path, tmp_path / "m.pt", None) + ["--detections", str(det)])
    assert "box -60,10,30,30 lies outside" in _one_error_line(res, det)


def test_predict_checks_the_checkpoint_against_models_info(named, tmp_path):
    from reflow6d.cli import main

    root, ckpt = named
    res = CliRunner().invoke(main, _predict_args(root, tmp_path, ckpt))
    assert res.exit_code == 0 and "warning" not in res.output, res.output
    changed = _variant(named, tmp_path, _grow_obj1)
    res = CliRunner().invoke(main, _predict_args(changed, tmp_path, ckpt))
    assert "obj 1: diameter" in _one_error_line(res, changed / "models" / "models_info.json")
    fewer = _variant(named, tmp_path / "fewer", _drop_obj2)
    res = CliRunner().invoke(main, _predict_args(fewer, tmp_path, ckpt))
    assert "lacks object(s) [2]" in _one_error_line(res, fewer / "models" / "models_info.json")
    res = CliRunner().invoke(main, _predict_args(changed, tmp_path, ckpt, models_info=False))
    assert res.exit_code == 0 and "warning" not in res.output, res.output      # nothing to check against
    old = _save(tmp_path / "old.pt")
    res = CliRunner().invoke(main, _predict_args(root, tmp_path, old))
    assert res.exit_code == 0, res.output
    assert res.stderr.count("warning:") == 1 and "cannot check" in res.stderr


def test_one_checkpoint_per_object_evaluates_every_target(named, tmp_path):
    """`reflow6d train --per-object` writes one checkpoint per object: evaluate takes them together, each object
    predicted by its own; an object in two checkpoints is refused."""
    from reflow6d.evaluate import evaluate_checkpoint

    root, _ = named
    one, two = _save(tmp_path / "one.pt", (1,), root), _save(tmp_path / "two.pt", (2,), root)
    m, paths = evaluate_checkpoint(root, "test", [one, two], tmp_path / "eval", vsd=False, progress=False)
    assert m["n_estimates"] == N_TARGETS and m["n_missing"] == 0
    assert m["checkpoint"] == [str(one), str(two)] and m["boxes"]["n_boxes"] == N_TARGETS
    from reflow6d.bop_results import read_results

    times = {}
    for r in read_results(paths["csv"]):      # BOP: one time per image, on every row of it
        times.setdefault((r["scene_id"], r["im_id"]), set()).add(r["time"])
    assert all(len(t) == 1 for t in times.values())
    both = _save(tmp_path / "both.pt", (1, 2), root)
    with pytest.raises(InputError, match="object 1 is also in"):
        evaluate_checkpoint(root, "test", [one, both], tmp_path / "eval2", vsd=False, progress=False)


# ------------------------------------------------------------------------------------------------- export
def _trained_like(path, root):
    """A checkpoint as `train` writes last.pt: the weights, their objects, the optimiser and schedule after a step."""
    import torch

    from reflow6d.checkpoint import checkpoint_objects, save_checkpoint
    from reflow6d.model import ReFlow6D
    from reflow6d.ranger import Ranger
    from reflow6d.train import load_config

    cfg = load_config("configs/train/reflow6d.yaml", SMALL)
    model = ReFlow6D(cfg.model, cfg.data.input_res, n_objects=2)
    optim = Ranger(model.parameters(), lr=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda it: 1.0)
    for p in model.parameters():
        p.grad = torch.full_like(p, 1e-3)
    optim.step()
    sched.step()
    save_checkpoint(path, model, cfg, [1, 2], 1, optim, sched, checkpoint_objects(root, [1, 2]))
    return path


@pytest.mark.slow
def test_export_is_weights_only_smaller_and_evaluates_and_predicts_the_same(named, tmp_path):
    import torch

    from reflow6d.cli import main

    root = named[0]
    full = _trained_like(tmp_path / "last.pt", root)
    slim = tmp_path / "model.pt"
    res = CliRunner().invoke(main, ["export", str(full), "--out", str(slim)])
    assert res.exit_code == 0 and res.output.startswith(f"wrote {slim}"), res.output
    st = torch.load(slim, weights_only=True)
    assert st["weights_only"] and "optimizer" not in st and st["obj_names"] == {1: "box", 2: "cylinder"}
    assert slim.stat().st_size < 0.5 * full.stat().st_size
    outs = {}
    for name, ckpt in (("full", full), ("slim", slim)):
        res = CliRunner().invoke(main, ["evaluate", "--data", str(root), "--checkpoint", str(ckpt), "--out",
                                        str(tmp_path / f"eval_{name}"), "--no-vsd", "--overlays", "0", "--quiet",
                                        "--runtime", "torch"])
        assert res.exit_code == 0, res.output
        args = _predict_args(root, tmp_path, ckpt) + ["--runtime", "torch"]
        args[args.index("--obj") + 1] = "cylinder"     # a name the checkpoint stores
        args[args.index("--out") + 1] = str(tmp_path / f"pred_{name}")
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 0, res.output
        metrics = json.loads((tmp_path / f"eval_{name}" / "metrics.json").read_text())
        outs[name] = ({k: v for k, v in metrics.items() if k != "checkpoint"},
                      json.loads((tmp_path / f"pred_{name}" / "poses.json").read_text())["poses"])
    assert outs["full"][1][0]["obj_id"] == 2
    drop_time = lambda poses: [{k: v for k, v in p.items() if k != "time"} for p in poses]  # noqa: E731
    assert outs["full"][0].keys() == outs["slim"][0].keys()
    assert drop_time(outs["full"][1]) == drop_time(outs["slim"][1])
    for key in ("AR_MSSD", "AR_MSPD", "n_estimates"):
        assert outs["full"][0][key] == outs["slim"][0][key]


def test_export_refuses_bad_input_and_resume_refuses_an_export(named, tmp_path):
    from reflow6d.cli import main

    res = CliRunner().invoke(main, ["export", str(tmp_path / "none.pt"), "--out", str(tmp_path / "x.pt")])
    assert "checkpoint not found" in _one_error_line(res, str(tmp_path / "none.pt"))
    (tmp_path / "junk.pt").write_bytes(b"junk")
    res = CliRunner().invoke(main, ["export", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "x.pt")])
    assert "cannot read checkpoint" in _one_error_line(res, str(tmp_path / "junk.pt"))
    from bop_fixture import write_fixture

    ds = write_fixture(tmp_path / "ds", n_images=2)
    run = tmp_path / "run"
    _trained_like(tmp_path / "full.pt", named[0])
    assert CliRunner().invoke(main, ["export", str(tmp_path / "full.pt"), "--out", str(run / "last.pt")]).exit_code == 0
    res = CliRunner().invoke(main, ["train", "--data", str(ds), "--out", str(run), "--resume", "--iterations", "1",
                                    "--set", "data.input_res=64", "--set", "model.head_channels=32"])
    assert "exported weights-only checkpoint" in _one_error_line(res, str(run / "last.pt"))


# ------------------------------------------------------------------------------------------------- one convention
def test_device_defaults_to_auto_and_resolves_to_the_cpu_here(monkeypatch):
    import torch

    from reflow6d.commands import evaluate_cmd, predict_cmd
    from reflow6d.infer import resolve_device

    for cmd in (evaluate_cmd, predict_cmd):
        assert next(p for p in cmd.params if p.name == "device").default == "auto"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu" and resolve_device("cuda:1") == "cuda:1"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda"


def test_predict_obj_takes_a_name_or_an_id_and_names_the_choices(named, tmp_path):
    from reflow6d.cli import main
    from reflow6d.predict import resolve_obj

    names = {1: "box", 2: "cylinder"}
    assert [resolve_obj(s, [1, 2], names) for s in ("box", "2", "obj_000001", None)] == [1, 2, 1, None]
    res = CliRunner().invoke(main, _predict_args(named[0], tmp_path, named[1]) + ["--obj", "mug", "--runtime", "torch"])
    assert "unknown object 'mug': there are 1 (box), 2 (cylinder)" in _one_error_line(res, "--obj")


@pytest.mark.slow
def test_evaluate_quiet_and_tqdm_disable_leave_no_progress_redraws(named, tmp_path):
    import os
    import subprocess

    from reflow6d.cli import main

    base = ["evaluate", "--data", str(named[0]), "--checkpoint", str(named[1]), "--no-vsd", "--overlays", "0",
            "--runtime", "torch"]
    loud = CliRunner().invoke(main, base + ["--out", str(tmp_path / "a")])
    assert loud.exit_code == 0 and "\r" in loud.output                    # the bars, without --quiet
    quiet = CliRunner().invoke(main, base + ["--out", str(tmp_path / "b"), "--quiet"])
    assert quiet.exit_code == 0 and "\r" not in quiet.output and "wrote " in quiet.output
    # tqdm reads TQDM_DISABLE when it is imported: a fresh process
    env = subprocess.run([sys.executable, "-m", "reflow6d.cli", *base, "--out", str(tmp_path / "c")], text=True,
                         capture_output=True, env=dict(os.environ, TQDM_DISABLE="1"), timeout=300)
    assert env.returncode == 0 and "\r" not in env.stdout + env.stderr and "wrote " in env.stdout, env.stderr
