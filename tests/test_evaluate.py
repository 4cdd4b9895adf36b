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
from reflow6d.evaluate import (
    evaluate_cmd,
    evaluate_estimates,
    load_detections,
    markdown_table,
)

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
    def from_checkpoint(cls, path, device="cpu"):
        return cls()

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
    assert m["AR_MSSD"] == 1.0 and m["AR"] is None and m["boxes"] == str(det_path)
    back = read_results(next(out.glob("*.csv")))
    assert sorted(r["score"] for r in back) == sorted(d["score"] for d in dets)    # detection scores kept
    assert len(list((out / "overlays").iterdir())) == 1


def test_predict_command(bop, tmp_path, oracle):
    from reflow6d.predict import predict_cmd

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
    from reflow6d.evaluate import evaluate_checkpoint
    from reflow6d.model import ReFlow6D
    from reflow6d.train import load_config, save_checkpoint

    root, _ = bop
    cfg = load_config("configs/reflow6d.yaml", ["data.input_res=64", "model.head_channels=32"])
    ckpt = tmp_path / "untrained.pt"
    save_checkpoint(ckpt, ReFlow6D(cfg.model, cfg.data.input_res), cfg, [1, 2], 0)
    m, paths = evaluate_checkpoint(root, "test", ckpt, tmp_path / "eval", vsd=True, progress=False)
    assert m["n_estimates"] == N_TARGETS and m["n_targets"] == N_TARGETS
    for key in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
        assert 0.0 <= m[key] <= 1.0
    assert len(read_results(paths["csv"])) == N_TARGETS and len(paths["overlays"]) == len(SCENE)
    assert json.loads(paths["metrics_json"].read_text())["checkpoint"] == str(ckpt)
