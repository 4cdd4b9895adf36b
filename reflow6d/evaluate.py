"""BOP evaluation of pose estimates on a dataset split, and the `reflow6d evaluate` command.

The core, `evaluate_estimates`, takes estimates as plain data (dicts with scene_id, im_id, obj_id, score, R, t,
time) and computes what bop_toolkit's eval_bop19_pose.py computes (n_top = -1, VSD delta 15 mm, taus and
thresholds 0.05..0.50 d, MSSD 0.05..0.50 d, MSPD 5..50 px at 640 px width, greedy matching by score, recall pooled
over the dataset), plus ADD(-S) accuracy at 0.02 / 0.05 / 0.1 d, rotation / translation error statistics and the
keypoint MAE. The command wraps it around a trained `reflow6d.infer.Predictor`.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import click
import numpy as np

from matting_render.errors import InputError
from matting_render.io import read_image, read_json, write_json, write_png

from . import metrics as M

# ------------------------------------------------------------------------------------------------- dataset


def _int_keys(d: dict) -> dict:
    return {int(k): v for k, v in d.items()}


def load_models(dataset_dir, obj_ids=None) -> tuple[dict, dict]:
    """(models_info {obj_id: dict}, meshes {obj_id: (vertices, faces)}) from DATASET/models/."""
    import trimesh

    models_dir = Path(dataset_dir) / "models"
    info = _int_keys(read_json(models_dir / "models_info.json"))
    meshes = {}
    for obj_id in sorted(info if obj_ids is None else obj_ids):
        if obj_id not in info:
            raise InputError(models_dir / "models_info.json", f"no entry for obj_id {obj_id}")
        p = models_dir / f"obj_{obj_id:06d}.ply"
        if not p.is_file():
            raise InputError(p, "file not found")
        m = trimesh.load(p, force="mesh", process=False)
        meshes[obj_id] = (np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
    return info, meshes


def object_names(dataset_dir) -> dict:
    """obj_id -> name from models/objects.yaml when present (else empty)."""
    p = Path(dataset_dir) / "models" / "objects.yaml"
    if not p.is_file():
        return {}
    import yaml

    data = yaml.safe_load(p.read_text()) or {}
    if isinstance(data, dict) and "objects" in data:
        data = data["objects"]
    names = {}
    items = data.items() if isinstance(data, dict) else enumerate(data, 1)
    for k, v in items:
        if isinstance(v, dict):
            k = v.get("obj_id", k)
            v = v.get("name", "")
        try:
            names[int(k)] = str(v)
        except (TypeError, ValueError):
            continue
    return names


def load_scenes(dataset_dir, split) -> dict:
    """scene_id -> {"dir", "gt", "info", "camera"} (JSON keys as ints) for every scene folder of the split."""
    split_dir = Path(dataset_dir) / split
    if not split_dir.is_dir():
        raise InputError(split_dir, "split folder not found")
    scenes = {}
    for d in sorted(split_dir.iterdir()):
        if not (d.is_dir() and d.name.isdigit()):
            continue
        info_p = d / "scene_gt_info.json"
        scenes[int(d.name)] = {
            "dir": d,
            "gt": _int_keys(read_json(d / "scene_gt.json")),
            "info": _int_keys(read_json(info_p)) if info_p.is_file() else {},
            "camera": _int_keys(read_json(d / "scene_camera.json")),
        }
    if not scenes:
        raise InputError(split_dir, "no scene folders (000000, ...) found")
    return scenes


def load_targets(dataset_dir, split, scenes, targets_filename="test_targets_bop19.json") -> tuple[list, str]:
    """BOP targets [{scene_id, im_id, obj_id, inst_count}]: the targets file for split 'test' when it exists,
    else derived from the GT as BOP derives it (instances with visib_fract >= 0.1)."""
    p = Path(dataset_dir) / targets_filename
    if split == "test" and p.is_file():
        targets = read_json(p)
        return [t for t in targets if t["scene_id"] in scenes], str(p)
    targets = []
    for scene_id, sc in scenes.items():
        for im_id, gts in sorted(sc["gt"].items()):
            counts = {}
            for gt_id, gt in enumerate(gts):
                vf = sc["info"].get(im_id, [{}] * len(gts))[gt_id].get("visib_fract", 1.0)
                if vf >= 0.1:
                    counts[gt["obj_id"]] = counts.get(gt["obj_id"], 0) + 1
            targets += [{"scene_id": scene_id, "im_id": im_id, "obj_id": o, "inst_count": c}
                        for o, c in sorted(counts.items())]
    return targets, "derived from scene_gt_info (visib_fract >= 0.1)"


def image_path(scene_dir: Path, kind: str, im_id: int) -> Path:
    for ext in (".png", ".jpg", ".tif"):
        p = scene_dir / kind / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    return scene_dir / kind / f"{im_id:06d}.png"


def cam_K(cam: dict) -> np.ndarray:
    return np.asarray(cam["cam_K"], np.float64).reshape(3, 3)


def gt_pose(gt: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(gt["cam_t_m2c"], np.float64).reshape(3)


def _image_width(dataset_dir, scenes) -> int | None:
    p = Path(dataset_dir) / "camera.json"
    if p.is_file():
        w = read_json(p).get("width")
        if w:
            return int(w)
    return None


def _gt_valid(gts, infos, im_targets: dict, visib_gt_min: float) -> list[bool]:
    """Which GT poses count (eval_calc_scores.py): visib_gt_min >= 0: target objects at least that visible;
    -1 (BOP19 default): the inst_count most visible instances of each target object."""
    vis = [infos[i].get("visib_fract", 1.0) if i < len(infos) else 1.0 for i in range(len(gts))]
    if visib_gt_min >= 0:
        return [gts[i]["obj_id"] in im_targets and vis[i] >= visib_gt_min for i in range(len(gts))]
    valid = [False] * len(gts)
    left = dict(im_targets)
    for i in sorted(range(len(gts)), key=lambda i: vis[i], reverse=True):
        o = gts[i]["obj_id"]
        if left.get(o, 0) > 0:
            valid[i] = True
            left[o] -= 1
    return valid


# ------------------------------------------------------------------------------------------------- core


def _stats(values) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if not v.size:
        return {"mean": None, "median": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max()), "n": int(v.size)}


def evaluate_estimates(dataset_dir, split: str, estimates: list[dict], targets_filename="test_targets_bop19.json",
                       vsd: bool = True, vsd_delta: float = M.VSD_DELTA, vsd_taus=M.VSD_TAUS,
                       max_sym_disc_step: float = M.MAX_SYM_DISC_STEP, visib_gt_min: float = -1.0,
                       progress: bool = True) -> dict:
    """BOP19 scores (AR, AR_VSD, AR_MSSD, AR_MSPD), ADD(-S) accuracies and error statistics, overall and per object.

    estimates: [{"scene_id", "im_id", "obj_id", "score", "R" (3x3 or 9), "t" (3, mm), "time"?}].
    VSD needs DATASET/SPLIT/SCENE/depth/IM.png (uint16, depth_scale from scene_camera.json, else camera.json);
    with `vsd=False` or depth missing, AR_VSD and AR are None.
    """
    from tqdm import tqdm

    from matting_render.depth_render import render_depth

    dataset_dir = Path(dataset_dir)
    scenes = load_scenes(dataset_dir, split)
    targets, targets_source = load_targets(dataset_dir, split, scenes, targets_filename)
    obj_ids = sorted({t["obj_id"] for t in targets})
    models_info, meshes = load_models(dataset_dir, obj_ids)
    syms = {o: M.get_symmetry_transformations(models_info[o], max_sym_disc_step) for o in obj_ids}
    kps = {o: M.model_keypoints(models_info[o]) for o in obj_ids}
    cam_json = read_json(dataset_dir / "camera.json") if (dataset_dir / "camera.json").is_file() else {}
    width = _image_width(dataset_dir, scenes)

    ests_org: dict = {}
    for i, e in enumerate(estimates):
        ests_org.setdefault((int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"])), []).append((i, e))

    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t["scene_id"], t["im_id"]), {})[t["obj_id"]] = t["inst_count"]

    kinds = ["mssd", "mspd", "ad", "add", "adi", "te"]
    groups = {k: [] for k in kinds}
    vsd_groups = [[] for _ in vsd_taus]
    have_vsd = vsd
    pairs = []  # one per valid GT: its paired estimate's errors (pairing by translation error, any size)

    items = sorted(by_image.items())
    for (scene_id, im_id), im_targets in tqdm(items, desc="evaluate", unit="img", disable=not progress):
        sc = scenes[scene_id]
        gts = sc["gt"].get(im_id)
        if gts is None:
            raise InputError(sc["dir"] / "scene_gt.json", f"no GT for image {im_id} listed in the targets")
        infos = sc["info"].get(im_id, [])
        cam = sc["camera"][im_id]
        K = cam_K(cam)
        valid = _gt_valid(gts, infos, im_targets, visib_gt_min)
        im_w = width
        depth_test = None
        if have_vsd or im_w is None:
            dp = image_path(sc["dir"], "depth", im_id)
            if dp.is_file():
                raw = read_image(dp, rgb=False).astype(np.float64)
                depth_test = raw * float(cam.get("depth_scale", cam_json.get("depth_scale", 1.0)))
                im_w = im_w or depth_test.shape[1]
            else:
                have_vsd = False
        if im_w is None:
            im_w = read_image(image_path(sc["dir"], "rgb", im_id)).shape[1]
        gt_depth_cache: dict = {}

        for obj_id, inst_count in sorted(im_targets.items()):
            info = models_info[obj_id]
            diam = float(info["diameter"])
            pts = meshes[obj_id][0]
            gt_ids = [g for g, gt in enumerate(gts) if gt["obj_id"] == obj_id]
            gt_valid = {g: valid[g] for g in gt_ids}
            cand = sorted(ests_org.get((scene_id, im_id, obj_id), []), key=lambda x: x[1]["score"],
                          reverse=True)[:inst_count]
            errs = {k: [] for k in kinds}
            vsd_errs = [[] for _ in vsd_taus]
            extra = {}
            for est_id, est in cand:
                R_e = np.asarray(est["R"], np.float64).reshape(3, 3)
                t_e = np.asarray(est["t"], np.float64).reshape(3)
                e = {k: {} for k in kinds}
                ev = [{} for _ in vsd_taus]
                depth_e = None
                for g in gt_ids:
                    R_g, t_g = gt_pose(gts[g])
                    # The toolkit's shortcut: poses whose bounding spheres do not overlap get an infinite error.
                    overlap = np.linalg.norm(t_e - t_g) < diam
                    inf = float("inf")
                    e["mssd"][g] = M.mssd(R_e, t_e, R_g, t_g, pts, syms[obj_id]) if overlap else inf
                    e["mspd"][g] = M.mspd(R_e, t_e, R_g, t_g, K, pts, syms[obj_id])
                    e["add"][g] = M.add(R_e, t_e, R_g, t_g, pts) if overlap else inf
                    e["adi"][g] = M.adi(R_e, t_e, R_g, t_g, pts) if overlap else inf
                    e["ad"][g] = e["adi"][g] if M.is_symmetric(info) else e["add"][g]
                    e["te"][g] = M.te(t_e, t_g)
                    extra[(est_id, g)] = {"re": M.re(R_e, R_g), "te": e["te"][g],
                                          "tz": abs(float(np.ravel(t_e)[2] - np.ravel(t_g)[2])),
                                          "kp": M.keypoint_mae(R_e, t_e, R_g, t_g, K, kps[obj_id], syms[obj_id])}
                    if have_vsd:
                        if not M.overlapping_sphere_projections(0.5 * diam, t_e, t_g):
                            v = [1.0] * len(vsd_taus)
                        else:
                            h, w = depth_test.shape
                            if depth_e is None:
                                depth_e = render_depth(meshes[obj_id], R_e, t_e, K, w, h)
                            if g not in gt_depth_cache:
                                gt_depth_cache[g] = render_depth(meshes[obj_id], R_g, t_g, K, w, h)
                            v = M.vsd_from_depths(depth_e, gt_depth_cache[g], depth_test, K, vsd_delta, vsd_taus,
                                                  True, diam)
                        for j in range(len(vsd_taus)):
                            ev[j][g] = v[j]
                for k in kinds:
                    errs[k].append({"est_id": est_id, "score": float(est["score"]),
                                    "errors": {g: M.normalise_error(k, x, diam, im_w) for g, x in e[k].items()}})
                for j in range(len(vsd_taus)):
                    vsd_errs[j].append({"est_id": est_id, "score": float(est["score"]), "errors": ev[j]})
            for k in kinds:
                groups[k].append({"obj_id": obj_id, "errs": errs[k], "gt_valid": gt_valid})
            for j in range(len(vsd_taus)):
                vsd_groups[j].append({"obj_id": obj_id, "errs": vsd_errs[j], "gt_valid": gt_valid})
            # Pair each valid GT with an estimate (greedy by score, nearest in translation) for the statistics.
            paired = {m["gt_id"]: m["est_id"] for m in M.match_poses(errs["te"], float("inf"), gt_valid)}
            for g in gt_ids:
                if not gt_valid[g]:
                    continue
                rec = {"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "gt_id": g,
                       "est_id": paired.get(g, -1)}
                if g in paired:
                    x = extra[(paired[g], g)]
                    eid = paired[g]
                    rec.update(re_deg=x["re"], te_mm=x["te"], tz_mm=x["tz"], keypoint_mae_px=x["kp"])
                    for k in ("ad", "mssd", "mspd"):
                        rec[f"{k}_norm"] = next(r["errors"][g] for r in errs[k] if r["est_id"] == eid)
                pairs.append(rec)

    def summary(sel) -> dict:
        gsel = {k: [g for g in groups[k] if sel(g)] for k in kinds}
        vsel = [[g for g in vg if sel(g)] for vg in vsd_groups]
        n_targets = M.recall(gsel["mssd"], 1.0)[2]
        out = {"n_targets": n_targets,
               "AR_MSSD": M.average_recall(gsel["mssd"], M.MSSD_THRESHOLDS),
               "AR_MSPD": M.average_recall(gsel["mspd"], M.MSPD_THRESHOLDS)}
        if have_vsd:
            out["AR_VSD"] = float(np.mean([M.average_recall(vg, M.VSD_THRESHOLDS) for vg in vsel]))
            out["AR"] = float(np.mean([out["AR_VSD"], out["AR_MSSD"], out["AR_MSPD"]]))
        else:
            out["AR_VSD"] = out["AR"] = None
        out["ADD(-S)"] = {str(th): M.recall(gsel["ad"], th)[0] for th in M.ADDS_THRESHOLDS}
        out["ADD"] = {str(th): M.recall(gsel["add"], th)[0] for th in M.ADDS_THRESHOLDS}
        out["ADI"] = {str(th): M.recall(gsel["adi"], th)[0] for th in M.ADDS_THRESHOLDS}
        ps = [p for p in pairs if sel(p)]
        out["n_missing"] = sum(p["est_id"] < 0 for p in ps)
        for key in ("re_deg", "te_mm", "tz_mm", "keypoint_mae_px"):   # tz: depth error, the hard part
            out[key] = _stats([p[key] for p in ps if key in p])
        return out

    result = {"dataset": dataset_dir.name, "split": split, "targets": targets_source,
              "n_estimates": len(estimates), "image_width": width, "vsd_delta": vsd_delta,
              "visib_gt_min": visib_gt_min, "max_sym_disc_step": max_sym_disc_step}
    result.update(summary(lambda g: True))
    result["per_object"] = {str(o): summary(lambda g, o=o: g["obj_id"] == o) for o in obj_ids}
    result["recall_curves"] = {
        "mssd": {str(th): M.recall(groups["mssd"], th)[0] for th in M.MSSD_THRESHOLDS},
        "mspd": {str(th): M.recall(groups["mspd"], th)[0] for th in M.MSPD_THRESHOLDS},
    }
    if have_vsd:
        result["recall_curves"]["vsd"] = {
            str(tau): {str(th): M.recall(vg, th)[0] for th in M.VSD_THRESHOLDS}
            for tau, vg in zip(vsd_taus, vsd_groups)}
    result["instances"] = pairs
    return result


# ------------------------------------------------------------------------------------------------- reports


def _fmt(x, pct=False) -> str:
    if x is None:
        return "-"
    return f"{100 * x:.1f}" if pct else f"{x:.2f}"


def markdown_table(result: dict, names: dict | None = None) -> str:
    """One row per object, the mean over objects, and the dataset (pooled, as BOP reports it)."""
    names = names or {}
    head = ("| object | targets | AR | AR_VSD | AR_MSSD | AR_MSPD | ADD(-S) 0.02d | 0.05d | 0.1d "
            "| re median (deg) | te median (mm) | keypoint MAE (px) |")
    lines = [f"BOP evaluation of `{result['dataset']}` / {result['split']} (recalls in %).", "", head,
             "|" + "---|" * 12]

    def row(label, s):
        a = s["ADD(-S)"]
        return (f"| {label} | {s['n_targets']} | {_fmt(s['AR'], 1)} | {_fmt(s['AR_VSD'], 1)} | "
                f"{_fmt(s['AR_MSSD'], 1)} | {_fmt(s['AR_MSPD'], 1)} | {_fmt(a['0.02'], 1)} | {_fmt(a['0.05'], 1)} | "
                f"{_fmt(a['0.1'], 1)} | {_fmt(s['re_deg']['median'])} | {_fmt(s['te_mm']['median'])} | "
                f"{_fmt(s['keypoint_mae_px']['mean'])} |")

    per = result["per_object"]
    for o, s in per.items():
        lines.append(row(f"{o} {names.get(int(o), '')}".strip(), s))

    def mean(key, sub=None):
        vals = [(s[key][sub] if sub else s[key]) for s in per.values()]
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    m = {"n_targets": sum(s["n_targets"] for s in per.values()), "AR": mean("AR"), "AR_VSD": mean("AR_VSD"),
         "AR_MSSD": mean("AR_MSSD"), "AR_MSPD": mean("AR_MSPD"),
         "ADD(-S)": {k: mean("ADD(-S)", k) for k in ("0.02", "0.05", "0.1")},
         "re_deg": {"median": mean("re_deg", "median")}, "te_mm": {"median": mean("te_mm", "median")},
         "keypoint_mae_px": {"mean": mean("keypoint_mae_px", "mean")}}
    lines.append(row("**mean over objects**", m))
    lines.append(row("**all (pooled)**", result))
    return "\n".join(lines) + "\n"


def draw_boxes(rgb: np.ndarray, K, boxes: list[tuple]) -> np.ndarray:
    """Draw projected 3D boxes on a copy of an RGB image: boxes = [(corners (8, 3) mm, R, t, (r, g, b))]."""
    import cv2

    img = np.ascontiguousarray(rgb[..., :3].copy() if rgb.ndim == 3 else np.repeat(rgb[..., None], 3, -1))
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) / max(float(img.max()), 1e-9) * 255, 0, 255).astype(np.uint8)
    for corners, R, t, color in boxes:
        if (M.transform_pts(corners, R, t)[:, 2] <= 0).any():
            continue
        uv = M.project_pts(corners, K, R, t)
        # cv2 draws on integer pixel centres with `shift` sub-pixel bits: pixel centre (0, 0) is our (0.0, 0.0).
        q = np.round(uv * 16).astype(np.int64)
        for a, b in M.BOX_EDGES:
            cv2.line(img, tuple(map(int, q[a])), tuple(map(int, q[b])), color, 1, cv2.LINE_AA, shift=4)
    return img


GREEN, BLUE = (0, 255, 0), (0, 0, 255)


# ------------------------------------------------------------------------------------------------- inference


def load_detections(path) -> list[dict]:
    """BOP detections JSON (list of {scene_id, image_id|im_id, category_id|obj_id, bbox [x, y, w, h], score})."""
    data = read_json(path)
    if isinstance(data, dict):
        data = data.get("detections", data.get("annotations", []))
    out = []
    for i, d in enumerate(data):
        try:
            out.append({"scene_id": int(d.get("scene_id", 0)), "im_id": int(d.get("image_id", d.get("im_id"))),
                        "obj_id": int(d.get("category_id", d.get("obj_id"))),
                        "bbox": [float(x) for x in d["bbox"]][:4], "score": float(d.get("score", 1.0))})
        except (KeyError, TypeError, ValueError):
            raise InputError(path, f"detection {i} lacks image_id / category_id / bbox") from None
    return out


def run_predictor(predictor, dataset_dir, split, scenes, targets, detections=None, progress=True) -> list[dict]:
    """Pose estimates for every target image: on the GT visible boxes, or on the given detections."""
    from tqdm import tqdm

    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t["scene_id"], t["im_id"]), set()).add(t["obj_id"])
    dets: dict = {}
    for d in detections or []:
        dets.setdefault((d["scene_id"], d["im_id"]), []).append(d)
    known = set(int(o) for o in predictor.obj_ids)
    estimates = []
    for (scene_id, im_id), objs in tqdm(sorted(by_image.items()), desc="predict", unit="img",
                                        disable=not progress):
        sc = scenes[scene_id]
        if detections is None:
            gts, infos = sc["gt"][im_id], sc["info"].get(im_id, [])
            jobs = []
            for g, gt in enumerate(gts):
                bb = infos[g].get("bbox_visib", [-1, -1, -1, -1]) if g < len(infos) else [-1, -1, -1, -1]
                if gt["obj_id"] in objs and gt["obj_id"] in known and bb[2] > 0 and bb[3] > 0:
                    jobs.append((gt["obj_id"], bb, None))
        else:
            jobs = [(d["obj_id"], d["bbox"], d["score"]) for d in dets.get((scene_id, im_id), [])
                    if d["obj_id"] in objs and d["obj_id"] in known]
        if not jobs:
            continue
        rgb = read_image(image_path(sc["dir"], "rgb", im_id))
        K = cam_K(sc["camera"][im_id])
        t0 = time.perf_counter()
        outs = predictor.predict(rgb, K, [tuple(j[1]) for j in jobs], [j[0] for j in jobs])
        elapsed = time.perf_counter() - t0
        for (obj_id, _, det_score), o in zip(jobs, outs):
            estimates.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id,
                              "score": float(det_score if det_score is not None else o.get("score", 1.0)),
                              "R": np.asarray(o["R"], np.float64).reshape(3, 3),
                              "t": np.asarray(o["t"], np.float64).reshape(3), "time": elapsed})
    return estimates


def write_overlays(dataset_dir, split, scenes, estimates, models_info, out_dir, max_images: int = 20) -> list:
    """PNG per image (at most max_images): GT 3D boxes green, estimated boxes blue."""
    by_image: dict = {}
    for e in estimates:
        by_image.setdefault((e["scene_id"], e["im_id"]), []).append(e)
    written = []
    for (scene_id, im_id), ests in sorted(by_image.items())[:max_images]:
        sc = scenes[scene_id]
        rgb = read_image(image_path(sc["dir"], "rgb", im_id))
        K = cam_K(sc["camera"][im_id])
        boxes = []
        objs = {e["obj_id"] for e in ests}
        for gt in sc["gt"][im_id]:
            if gt["obj_id"] in objs:
                boxes.append((M.box_corners(models_info[gt["obj_id"]]), *gt_pose(gt), GREEN))
        for e in ests:
            boxes.append((M.box_corners(models_info[e["obj_id"]]), e["R"], e["t"], BLUE))
        p = Path(out_dir) / f"{scene_id:06d}_{im_id:06d}.png"
        write_png(p, draw_boxes(rgb, K, boxes))
        written.append(p)
    return written


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_reports(result: dict, out_dir, names=None) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    write_json(out_dir / "metrics.json", _jsonable(result))
    md = out_dir / "metrics.md"
    from matting_render.io import atomic_target

    with atomic_target(md) as tmp:
        tmp.write_text(markdown_table(result, names))
    return out_dir / "metrics.json", md


def evaluate_checkpoint(data, split, checkpoint, out, detections=None, method="reflow6d", device="cpu",
                        targets_filename="test_targets_bop19.json", vsd=True, n_overlays=20,
                        progress=True) -> tuple[dict, dict]:
    """Predict with a checkpoint on a split, score it, and write metrics.json, metrics.md, the BOP results CSV
    and overlays under `out`. Returns (metrics, {"metrics_json", "metrics_md", "csv", "overlays": [...]})."""
    from .bop_results import results_filename, write_results
    from .infer import Predictor

    data, out, checkpoint = Path(data), Path(out), Path(checkpoint)
    if not checkpoint.is_file():
        raise InputError(checkpoint, "checkpoint not found")
    scenes = load_scenes(data, split)
    targets, _ = load_targets(data, split, scenes, targets_filename)
    dets = load_detections(detections) if detections else None
    predictor = Predictor.from_checkpoint(checkpoint, device=device)
    estimates = run_predictor(predictor, data, split, scenes, targets, dets, progress)
    out.mkdir(parents=True, exist_ok=True)
    csv = write_results(out / results_filename(method, data.name, split), estimates)
    result = evaluate_estimates(data, split, estimates, targets_filename, vsd=vsd, progress=progress)
    result["method"], result["checkpoint"] = method, str(checkpoint)
    result["boxes"] = str(detections) if detections else "GT visible boxes (scene_gt_info bbox_visib)"
    models_info = _int_keys(read_json(data / "models" / "models_info.json"))
    overlays = write_overlays(data, split, scenes, estimates, models_info, out / "overlays", n_overlays)
    mj, md = write_reports(result, out, object_names(data))
    return result, {"metrics_json": mj, "metrics_md": md, "csv": csv, "overlays": overlays}


@click.command("evaluate")
@click.option("--data", "data", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="BOP dataset folder (models/, SPLIT/, camera.json, test_targets_bop19.json).")
@click.option("--split", default="test", show_default=True, help="Split folder to evaluate.")
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Trained ReFlow6D checkpoint (.pt).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: metrics.json, metrics.md, the BOP results CSV, overlays/.")
@click.option("--detections", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="BOP detections JSON to take the boxes from (default: the GT visible boxes).")
@click.option("--method", default="reflow6d", show_default=True, help="METHOD part of METHOD_DATASET-test.csv.")
@click.option("--device", default="cpu", show_default=True, help="Torch device for the network.")
@click.option("--targets", "targets_filename", default="test_targets_bop19.json", show_default=True,
              help="Targets file in the dataset folder (used for split 'test').")
@click.option("--no-vsd", is_flag=True, help="Skip VSD (no depth renders); AR_VSD and AR are then not reported.")
@click.option("--overlays", "n_overlays", default=20, show_default=True, help="Number of overlay images to write.")
def evaluate_cmd(data, split, checkpoint, out, detections, method, device, targets_filename, no_vsd, n_overlays):
    """Run ReFlow6D on a split and score it with the BOP toolkit's metrics (AR, ADD(-S), keypoint MAE)."""
    _, paths = evaluate_checkpoint(data, split, checkpoint, out, detections, method, device, targets_filename,
                                   vsd=not no_vsd, n_overlays=n_overlays)
    click.echo(paths["metrics_md"].read_text())
    click.echo(f"wrote {paths['metrics_json']}, {paths['metrics_md']}, {paths['csv']} and "
               f"{len(paths['overlays'])} overlays in {Path(out) / 'overlays'}")
