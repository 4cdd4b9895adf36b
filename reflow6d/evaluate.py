"""BOP evaluation of pose estimates on a dataset split or a pack's test crops (`reflow6d evaluate`).

The core, `evaluate_estimates`, takes estimates as plain data (dicts with scene_id, im_id, obj_id, score, R, t,
time) and computes what bop_toolkit's eval_bop19_pose.py computes (n_top = -1, VSD delta 15 mm, taus and
thresholds 0.05..0.50 d, MSSD 0.05..0.50 d, MSPD 5..50 px at 640 px width, greedy matching by score, recall pooled
over the dataset), plus ADD(-S) accuracy at 0.02 / 0.05 / 0.1 d, rotation / translation error statistics and the
keypoint MAE. `evaluate_checkpoint` wraps it around a trained `reflow6d.infer.Predictor` (the `reflow6d evaluate`
command, reflow6d.commands); `evaluate_pack` does the same on a pack's test crops (reflow6d.pack). The dataset is
read through `matting_render.bop`. No click or scipy here: the learner machine imports this module.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from matting_render import bop
from matting_render.errors import InputError
from matting_render.io import read_image, read_json, write_json, write_png

from . import metrics as M

KINDS = ("mssd", "mspd", "ad", "add", "adi", "te")   # the per-GT errors scored besides VSD

# ------------------------------------------------------------------------------------------------- dataset


def load_targets(dataset_dir, split, scenes, targets_filename=bop.TARGETS_FILE) -> tuple[list, str]:
    """BOP targets [{scene_id, im_id, obj_id, inst_count}]: the targets file for split 'test' when it exists,
    else derived from the GT as BOP derives it (instances with visib_fract >= 0.1). `scenes`: bop.read_split."""
    targets = bop.read_targets(dataset_dir, targets_filename) if split == "test" else None
    if targets is not None:
        return [t for t in targets if t["scene_id"] in scenes], str(Path(dataset_dir) / targets_filename)
    targets = [t for scene_id, sc in scenes.items() for t in bop.derive_targets(scene_id, sc.gt, sc.gt_info)]
    return targets, f"derived from scene_gt_info (visib_fract >= {bop.TARGET_MIN_VISIB})"


def gt_pose(gt: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(gt["cam_t_m2c"], np.float64).reshape(3)


def _image_width(camera: dict) -> int | None:
    """Image width from camera.json (as bop.read_camera gives it), None when it has none."""
    w = camera.get("width")
    return int(w) if w else None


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


@dataclass(frozen=True)
class _Model:
    """What scoring needs of one object."""

    info: dict
    mesh: tuple                  # (vertices (n, 3) mm, faces)
    syms: list                   # M.get_symmetry_transformations
    keypoints: np.ndarray

    @property
    def diameter(self) -> float:
        return float(self.info["diameter"])

    @property
    def pts(self) -> np.ndarray:
        return self.mesh[0]


@dataclass
class _ImageView:
    """One target image: its GT, camera, which GTs count, the width MSPD is scaled by, the test depth (mm, None
    when VSD is off or the image has none) and the depth renders of its poses (filled lazily)."""

    scene_id: int
    im_id: int
    gts: list
    K: np.ndarray
    valid: list
    width: int
    depth: np.ndarray | None
    renders: dict = field(default_factory=dict)


@dataclass
class _Scores:
    """Everything the summaries are computed from: match groups per error kind and per VSD tau (one group per
    image and object), and one record per valid GT with the errors of the estimate paired with it."""

    groups: dict
    vsd_groups: list
    pairs: list = field(default_factory=list)


def _stats(values) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if not v.size:
        return {"mean": None, "median": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max()), "n": int(v.size)}


def _load_models(dataset_dir, obj_ids, max_sym_disc_step) -> dict[int, _Model]:
    """What scoring needs of each target object: models_info entry, mesh arrays, symmetries, keypoints."""
    infos = bop.read_models_info(dataset_dir)
    out = {}
    for o in obj_ids:
        info, mesh = bop.model_info(infos, o, dataset_dir), bop.read_model(dataset_dir, o)
        arrays = (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
        out[o] = _Model(info, arrays, M.get_symmetry_transformations(info, max_sym_disc_step),
                        M.model_keypoints(info))
    return out


def _estimates_by_key(estimates) -> dict:
    """(scene_id, im_id, obj_id) -> [(index in `estimates`, estimate)] in input order."""
    out: dict = {}
    for i, e in enumerate(estimates):
        out.setdefault((int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"])), []).append((i, e))
    return out


def _targets_by_image(targets) -> dict:
    """(scene_id, im_id) -> {obj_id: inst_count}."""
    out: dict = {}
    for t in targets:
        out.setdefault((t["scene_id"], t["im_id"]), {})[t["obj_id"]] = t["inst_count"]
    return out


def _read_depth(scene: bop.Scene, im_id: int, camera: dict) -> np.ndarray | None:
    """Test depth (mm) of an image (depth_scale from scene_camera.json, else camera.json), None without a file."""
    p = bop.image_path(scene.dir, "depth", im_id)
    if not p.is_file():
        return None
    return read_image(p, rgb=False).astype(np.float64) * bop.depth_scale(scene, im_id, camera)


def _image_view(scene: bop.Scene, im_id: int, im_targets: dict, camera: dict, width: int | None,
                want_depth: bool, visib_gt_min: float) -> _ImageView:
    """The image's view for scoring; its depth is read when VSD is wanted or the width is unknown."""
    gts = scene.gt.get(im_id)
    if gts is None:
        raise InputError(scene.json_path("scene_gt"), f"no GT for image {im_id} listed in the targets")
    K = scene.K(im_id)
    valid = _gt_valid(gts, scene.gt_info.get(im_id, []), im_targets, visib_gt_min)
    depth = _read_depth(scene, im_id, camera) if want_depth or width is None else None
    if width is None:
        width = depth.shape[1] if depth is not None else read_image(bop.image_path(scene.dir, "rgb", im_id)).shape[1]
    return _ImageView(scene.scene_id, im_id, gts, K, valid, width, depth if want_depth else None)


def _pose_errors(R_e, t_e, R_g, t_g, K, model: _Model) -> tuple[dict, dict]:
    """Raw errors of one estimate against one GT pose: ({kind: error}, {"re", "te", "tz", "kp"} statistics)."""
    # The toolkit's shortcut: poses whose bounding spheres do not overlap get an infinite error.
    overlap = np.linalg.norm(t_e - t_g) < model.diameter
    inf = float("inf")
    pts, syms = model.pts, model.syms
    e = {"mssd": M.mssd(R_e, t_e, R_g, t_g, pts, syms) if overlap else inf,
         "mspd": M.mspd(R_e, t_e, R_g, t_g, K, pts, syms),
         "add": M.add(R_e, t_e, R_g, t_g, pts) if overlap else inf,
         "adi": M.adi(R_e, t_e, R_g, t_g, pts) if overlap else inf,
         "te": M.te(t_e, t_g)}
    e["ad"] = e["adi"] if M.is_symmetric(model.info) else e["add"]
    stats = {"re": M.re(R_e, R_g), "te": e["te"], "tz": abs(float(np.ravel(t_e)[2] - np.ravel(t_g)[2])),
             "kp": M.keypoint_mae(R_e, t_e, R_g, t_g, K, model.keypoints, syms)}
    return e, stats


def _render(image: _ImageView, key, model: _Model, R, t) -> np.ndarray:
    """Depth render (mm) of the model at (R, t) in the image, once per key."""
    from matting_render.depth_render import render_depth

    if key not in image.renders:
        h, w = image.depth.shape
        image.renders[key] = render_depth(model.mesh, R, t, image.K, w, h)
    return image.renders[key]


def _vsd_errors(image: _ImageView, model: _Model, est_id: int, R_e, t_e, g: int, vsd_delta, vsd_taus) -> list:
    """VSD (one error per tau) of estimate `est_id` against GT `g` of the image."""
    R_g, t_g = gt_pose(image.gts[g])
    if not M.overlapping_sphere_projections(0.5 * model.diameter, t_e, t_g):
        return [1.0] * len(vsd_taus)
    depth_e = _render(image, ("est", est_id), model, R_e, t_e)
    depth_g = _render(image, ("gt", g), model, R_g, t_g)
    return M.vsd_from_depths(depth_e, depth_g, image.depth, image.K, vsd_delta, vsd_taus, True, model.diameter)


def _score_estimate(image: _ImageView, model: _Model, est_id: int, est: dict, gt_ids: list, vsd_delta,
                    vsd_taus) -> tuple[dict, list, dict]:
    """One estimate against the image's GTs `gt_ids` of its object: ({kind: {g: normalised error}},
    [{g: VSD error} per tau] (empty without depth), {g: statistics})."""
    R_e = np.asarray(est["R"], np.float64).reshape(3, 3)
    t_e = np.asarray(est["t"], np.float64).reshape(3)
    errors = {k: {} for k in KINDS}
    vsd = [{} for _ in vsd_taus]
    stats = {}
    for g in gt_ids:
        raw, stats[g] = _pose_errors(R_e, t_e, *gt_pose(image.gts[g]), image.K, model)
        for k in KINDS:
            errors[k][g] = M.normalise_error(k, raw[k], model.diameter, image.width)
        if image.depth is not None:
            for j, v in enumerate(_vsd_errors(image, model, est_id, R_e, t_e, g, vsd_delta, vsd_taus)):
                vsd[j][g] = v
    return errors, vsd, stats


def _score_object(scores: _Scores, image: _ImageView, obj_id: int, candidates: list, model: _Model, vsd_delta,
                  vsd_taus) -> None:
    """Score the image's estimates `candidates` [(est_id, est)] of one object: one match group per error kind
    and tau, and a pairing record per valid GT, added to `scores`."""
    gt_ids = [g for g, gt in enumerate(image.gts) if gt["obj_id"] == obj_id]
    gt_valid = {g: image.valid[g] for g in gt_ids}
    errs = {k: [] for k in KINDS}
    vsd_errs = [[] for _ in vsd_taus]
    stats = {}
    for est_id, est in candidates:
        errors, vsd, est_stats = _score_estimate(image, model, est_id, est, gt_ids, vsd_delta, vsd_taus)
        score = float(est["score"])
        for k in KINDS:
            errs[k].append({"est_id": est_id, "score": score, "errors": errors[k]})
        for j in range(len(vsd_taus)):
            vsd_errs[j].append({"est_id": est_id, "score": score, "errors": vsd[j]})
        stats.update({(est_id, g): s for g, s in est_stats.items()})
    for k in KINDS:
        scores.groups[k].append({"obj_id": obj_id, "errs": errs[k], "gt_valid": gt_valid})
    for j in range(len(vsd_taus)):
        scores.vsd_groups[j].append({"obj_id": obj_id, "errs": vsd_errs[j], "gt_valid": gt_valid})
    scores.pairs += _pair_records(image, obj_id, gt_valid, errs, stats, vsd_errs)


def _pair_records(image: _ImageView, obj_id: int, gt_valid: dict, errs: dict, stats: dict,
                  vsd_errs: list = ()) -> list[dict]:
    """One record per valid GT, with the errors of the estimate paired with it (greedy by score, nearest in
    translation, any size; est_id -1 and no errors when none is left) for the error statistics and per-target
    scores (bench/ablation.py's bootstrap): normalised AD, MSSD, MSPD and, with depth, VSD per tau."""
    paired = {m["gt_id"]: m["est_id"] for m in M.match_poses(errs["te"], float("inf"), gt_valid)}
    records = []
    for g, ok in gt_valid.items():
        if not ok:
            continue
        rec = {"scene_id": image.scene_id, "im_id": image.im_id, "obj_id": obj_id, "gt_id": g,
               "est_id": paired.get(g, -1)}
        if g in paired:
            eid = paired[g]
            x = stats[(eid, g)]
            rec.update(re_deg=x["re"], te_mm=x["te"], tz_mm=x["tz"], keypoint_mae_px=x["kp"])
            for k in ("ad", "mssd", "mspd"):
                rec[f"{k}_norm"] = next(r["errors"][g] for r in errs[k] if r["est_id"] == eid)
            vsd = [next((r["errors"][g] for r in per_tau if r["est_id"] == eid and g in r["errors"]), None)
                   for per_tau in vsd_errs]
            if vsd and None not in vsd:
                rec["vsd"] = vsd
        records.append(rec)
    return records


def _summary(scores: _Scores, have_vsd: bool, sel) -> dict:
    """Recalls, AR and error statistics over the groups and pairs for which `sel` (a predicate) holds."""
    gsel = {k: [g for g in scores.groups[k] if sel(g)] for k in KINDS}
    vsel = [[g for g in vg if sel(g)] for vg in scores.vsd_groups]
    out = {"n_targets": M.recall(gsel["mssd"], 1.0)[2],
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
    ps = [p for p in scores.pairs if sel(p)]
    out["n_missing"] = sum(p["est_id"] < 0 for p in ps)
    for key in ("re_deg", "te_mm", "tz_mm", "keypoint_mae_px"):   # tz: depth error, the hard part
        out[key] = _stats([p[key] for p in ps if key in p])
    return out


def _recall_curves(scores: _Scores, have_vsd: bool, vsd_taus) -> dict:
    """Pooled recall at each threshold: MSSD, MSPD and (with VSD) VSD per tau."""
    curves = {"mssd": {str(th): M.recall(scores.groups["mssd"], th)[0] for th in M.MSSD_THRESHOLDS},
              "mspd": {str(th): M.recall(scores.groups["mspd"], th)[0] for th in M.MSPD_THRESHOLDS}}
    if have_vsd:
        curves["vsd"] = {str(tau): {str(th): M.recall(vg, th)[0] for th in M.VSD_THRESHOLDS}
                         for tau, vg in zip(vsd_taus, scores.vsd_groups)}
    return curves


def evaluate_estimates(dataset_dir, split: str, estimates: list[dict], targets_filename=bop.TARGETS_FILE,
                       vsd: bool = True, vsd_delta: float = M.VSD_DELTA, vsd_taus=M.VSD_TAUS,
                       max_sym_disc_step: float = M.MAX_SYM_DISC_STEP, visib_gt_min: float = -1.0,
                       progress: bool = True) -> dict:
    """BOP19 scores (AR, AR_VSD, AR_MSSD, AR_MSPD), ADD(-S) accuracies and error statistics, overall and per object.

    estimates: [{"scene_id", "im_id", "obj_id", "score", "R" (3x3 or 9), "t" (3, mm), "time"?}].
    VSD needs DATASET/SPLIT/SCENE/depth/IM.png (uint16, depth_scale from scene_camera.json, else camera.json);
    with `vsd=False` or depth missing, AR_VSD and AR are None.
    """
    dataset_dir = Path(dataset_dir)
    scenes = bop.read_split(dataset_dir, split)
    targets, targets_source = load_targets(dataset_dir, split, scenes, targets_filename)
    obj_ids = sorted({t["obj_id"] for t in targets})
    models = _load_models(dataset_dir, obj_ids, max_sym_disc_step)
    camera = bop.read_camera(dataset_dir)
    width = _image_width(camera)

    def view(scene_id, im_id, im_targets, want_depth):
        return _image_view(scenes[scene_id], im_id, im_targets, camera, width, want_depth, visib_gt_min)

    head = {"dataset": dataset_dir.name, "split": split, "targets": targets_source, "image_width": width}
    return score_estimates(head, targets, view, models, estimates, vsd, vsd_delta, vsd_taus, max_sym_disc_step,
                           visib_gt_min, progress)


def score_estimates(head: dict, targets: list, view, models: dict, estimates: list[dict], vsd: bool = True,
                    vsd_delta: float = M.VSD_DELTA, vsd_taus=M.VSD_TAUS, max_sym_disc_step: float = M.MAX_SYM_DISC_STEP,
                    visib_gt_min: float = -1.0, progress: bool = True) -> dict:
    """evaluate_estimates from what it read: `head` (dataset, split, targets, image_width of the result), the
    targets, `view(scene_id, im_id, im_targets, want_depth)` -> _ImageView of a target image, and the _Model of
    each target object (`models`). A dataset folder or a pack (reflow6d.pack) provides them."""
    from tqdm import tqdm

    by_key = _estimates_by_key(estimates)
    scores = _Scores({k: [] for k in KINDS}, [[] for _ in vsd_taus])
    have_vsd = vsd          # turns False at the first image without a depth file
    items = sorted(_targets_by_image(targets).items())
    for (scene_id, im_id), im_targets in tqdm(items, desc="evaluate", unit="img", disable=not progress):
        image = view(scene_id, im_id, im_targets, have_vsd)
        have_vsd = have_vsd and image.depth is not None
        for obj_id, inst_count in sorted(im_targets.items()):
            cand = sorted(by_key.get((scene_id, im_id, obj_id), []), key=lambda x: x[1]["score"],
                          reverse=True)[:inst_count]
            _score_object(scores, image, obj_id, cand, models[obj_id], vsd_delta, vsd_taus)

    result = dict(head, n_estimates=len(estimates), vsd_delta=vsd_delta, visib_gt_min=visib_gt_min,
                  max_sym_disc_step=max_sym_disc_step)
    obj_ids = sorted({t["obj_id"] for t in targets})
    result.update(_summary(scores, have_vsd, lambda g: True))
    result["per_object"] = {str(o): _summary(scores, have_vsd, lambda g, o=o: g["obj_id"] == o) for o in obj_ids}
    result["recall_curves"] = _recall_curves(scores, have_vsd, vsd_taus)
    result["instances"] = scores.pairs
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
    lines = [f"BOP evaluation of `{result['dataset']}` / {result['split']} (recalls in %).", ""]
    if "boxes" in result:
        lines += [f"Boxes: {result['boxes'].get('description', result['boxes'].get('source'))}.", ""]
    lines += [head, "|" + "---|" * 12]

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


# ------------------------------------------------------------------------------------------------- detections


def load_detections(path) -> list[dict]:
    """BOP detections JSON (list of {scene_id, image_id|im_id, category_id|obj_id, bbox [x, y, w, h], score})."""
    data = read_json(path)
    if isinstance(data, dict):
        data = data.get("detections", data.get("annotations", []))
    if not isinstance(data, list):
        raise InputError(path, "expected a list of detections (or {\"detections\": [...]})")
    out = []
    for i, d in enumerate(data):
        if not isinstance(d, dict):
            raise InputError(path, f"detection {i} is not an object with image_id, category_id, bbox")
        try:
            out.append({"scene_id": int(d.get("scene_id", 0)), "im_id": int(d.get("image_id", d.get("im_id"))),
                        "obj_id": int(d.get("category_id", d.get("obj_id"))),
                        "bbox": [float(x) for x in d["bbox"]][:4], "score": float(d.get("score", 1.0))})
        except (KeyError, TypeError, ValueError):
            raise InputError(path, f"detection {i} lacks image_id / category_id / bbox") from None
    return out


# ------------------------------------------------------------------------------------------------- boxes
GT_BOXES = "GT visible boxes (scene_gt_info bbox_visib)"


def clip_box(box, width: int, height: int) -> list[float] | None:
    """The part of a box (x, y, w, h: pixels x .. x + w - 1) inside a width x height image; None when empty."""
    x, y, w, h = (float(v) for v in box)
    x0, y0, x1, y1 = max(x, 0.0), max(y, 0.0), min(x + w, float(width)), min(y + h, float(height))
    return [x0, y0, x1 - x0, y1 - y0] if x1 > x0 and y1 > y0 else None


def box_iou(a, b) -> float:
    """Intersection over union of two boxes (x, y, w, h)."""
    inter = clip_box([a[0] - b[0], a[1] - b[1], a[2], a[3]], b[2], b[3])   # a in b's frame, cut to b
    i = inter[2] * inter[3] if inter else 0.0
    return float(i / (a[2] * a[3] + b[2] * b[3] - i))


def box_draws(seed: int, scene_id: int, im_id: int, gt_index: int) -> np.ndarray:
    """The 4 standard normal draws that jitter one GT instance's box: seeded by the instance, so a seed gives the
    same boxes whatever else is evaluated, and every noise level scales the same draws."""
    return np.random.default_rng([seed, scene_id, im_id, gt_index]).standard_normal(4)


def jitter_box(box, sigma: float, z) -> list[float]:
    """A box as a detector might give it: its centre shifted by sigma * z[0], sigma * z[1] times its width,
    height, and width, height scaled by exp(sigma * z[2]), exp(sigma * z[3]). sigma 0: the box as it is."""
    from .data import box_center

    if sigma == 0:
        return [float(v) for v in box]
    x, y, w, h = (float(v) for v in box)
    c = box_center(box) + sigma * np.asarray(z[:2], np.float64) * [w, h]
    w2, h2 = w * float(np.exp(sigma * z[2])), h * float(np.exp(sigma * z[3]))
    return [float(c[0]) - (w2 - 1) / 2, float(c[1]) - (h2 - 1) / 2, w2, h2]


def _gt_boxes(sc: bop.Scene, im_id: int, objs) -> list[tuple[int, int, list]]:
    """(gt index, obj_id, bbox_visib) of the image's GT instances of `objs` that have a visible box."""
    gts, infos = sc.gt[im_id], sc.gt_info.get(im_id, [])
    out = []
    for g, gt in enumerate(gts):
        bb = infos[g].get("bbox_visib", [-1, -1, -1, -1]) if g < len(infos) else [-1, -1, -1, -1]
        if gt["obj_id"] in objs and bb[2] > 0 and bb[3] > 0:
            out.append((g, gt["obj_id"], bb))
    return out


def box_description(noise: float, seed: int) -> str:
    if not noise:
        return GT_BOXES
    return (f"GT visible boxes jittered like a detector's: centre + N(0, {noise:g}) x box size per axis, sides x "
            f"exp(N(0, {noise:g})), seed {seed}, clipped to the image")


def target_boxes(root, scenes, targets, known, detections=None, noise: float = 0.0,
                 seed: int = 0) -> tuple[dict, dict]:
    """The boxes to run the network on: ({(scene_id, im_id): [(obj_id, box, detection score or None)]}, their
    record for metrics.json). Boxes of the target objects the predictor knows (`known`): the given detections,
    else the GT visible boxes, jittered by `noise` (jitter_box, box_draws) and clipped to the image; a jittered box
    left empty is dropped (a missed detection: its target counts as missing)."""
    objs_of: dict = {}
    for t in targets:
        objs_of.setdefault((t["scene_id"], t["im_id"]), set()).add(t["obj_id"])
    jobs: dict = {}
    if detections is not None:
        for d in detections:
            if d["obj_id"] in objs_of.get((d["scene_id"], d["im_id"]), ()) and d["obj_id"] in known:
                jobs.setdefault((d["scene_id"], d["im_id"]), []).append((d["obj_id"], d["bbox"], d["score"]))
        return jobs, {"source": "detections", "n_boxes": sum(map(len, jobs.values()))}
    sizes, ious, dropped = {}, [], 0
    for (scene_id, im_id), objs in sorted(objs_of.items()):
        sc = scenes[scene_id]
        for g, obj_id, bb in _gt_boxes(sc, im_id, objs & set(known)):
            box = [float(v) for v in bb]
            if noise:
                if scene_id not in sizes:
                    sizes[scene_id] = bop.image_size(root, sc)
                box = clip_box(jitter_box(bb, noise, box_draws(seed, scene_id, im_id, g)), *sizes[scene_id])
                if box is None:
                    dropped += 1
                    continue
                ious.append(box_iou(box, bb))
            jobs.setdefault((scene_id, im_id), []).append((obj_id, box, None))
    record = {"source": "gt_noisy" if noise else "gt", "description": box_description(noise, seed),
              "noise": float(noise), "seed": int(seed) if noise else None,
              "n_boxes": sum(map(len, jobs.values())), "n_dropped": dropped,
              "mean_iou_with_gt": float(np.mean(ious)) if ious else (None if noise else 1.0)}
    return jobs, record


# ------------------------------------------------------------------------------------------------- inference
def run_predictor(predictor, scenes, jobs: dict, progress=True) -> list[dict]:
    """Pose estimates for the boxes `jobs` ({(scene_id, im_id): [(obj_id, box, detection score or None)]}, as
    target_boxes gives them); an estimate's score is its detection's, else the predictor's."""
    from tqdm import tqdm

    estimates = []
    for (scene_id, im_id), im_jobs in tqdm(sorted(jobs.items()), desc="predict", unit="img", disable=not progress):
        sc = scenes[scene_id]
        rgb = read_image(bop.image_path(sc.dir, "rgb", im_id))
        t0 = time.perf_counter()
        outs = predictor.predict(rgb, sc.K(im_id), [tuple(j[1]) for j in im_jobs], [j[0] for j in im_jobs])
        elapsed = time.perf_counter() - t0
        for (obj_id, _, det_score), o in zip(im_jobs, outs):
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
        rgb = read_image(bop.image_path(sc.dir, "rgb", im_id))
        K = sc.K(im_id)
        boxes = []
        objs = {e["obj_id"] for e in ests}
        for gt in sc.gt[im_id]:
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


def _check_box_noise(detections, noises) -> None:
    if detections and any(noises):
        raise InputError("--box-noise", "jitters the GT boxes; with --detections the detector's boxes are used "
                                        "as they are (give one or the other)")


def evaluate_checkpoint(data, split, checkpoint, out, detections=None, method="reflow6d", device="cpu",
                        targets_filename=bop.TARGETS_FILE, vsd=True, n_overlays=20, progress=True,
                        box_noise: float = 0.0, box_seed: int = 0, runtime: str = "auto") -> tuple[dict, dict]:
    """Predict with a checkpoint (or a list of them, one per object: `reflow6d train --per-object`) on a split,
    score it, and write metrics.json, metrics.md, the BOP results CSV and overlays under `out`. Boxes:
    `detections` (a BOP detections JSON), else the GT visible boxes jittered by `box_noise` with `box_seed`
    (target_boxes; 0: as they are); metrics.json's "boxes" says which. The checkpoints' objects are checked
    against the dataset's models_info.json and objects.yaml first (Predictor.check_objects). Returns (metrics,
    {"metrics_json", "metrics_md", "csv", "overlays": [...]})."""
    from .bop_results import results_filename, write_results

    data, out = Path(data), Path(out)
    checkpoints = _checkpoint_files(checkpoint)
    _check_box_noise(detections, [box_noise])
    names = bop.object_names(data)        # read first: a bad objects.yaml fails before the predictions
    infos = bop.read_models_info(data)
    scenes = bop.read_split(data, split)
    targets, _ = load_targets(data, split, scenes, targets_filename)
    dets = load_detections(detections) if detections else None
    predictors = _predictors(checkpoints, device, infos, names, bop.models_info_path(data),
                             bop.objects_yaml_path(data), runtime)
    jobs, boxes = target_boxes(data, scenes, targets, {int(o) for p in predictors for o in p.obj_ids}, dets,
                               box_noise, box_seed)
    estimates = _per_predictor(predictors, jobs, lambda p, mine: run_predictor(p, scenes, mine, progress))
    if detections:
        boxes.update(file=str(detections), description=f"detections {detections}")
    out.mkdir(parents=True, exist_ok=True)
    csv = write_results(out / results_filename(method, data.name, split), estimates)
    result = evaluate_estimates(data, split, estimates, targets_filename, vsd=vsd, progress=progress)
    result["method"], result["boxes"] = method, boxes
    result["checkpoint"] = str(checkpoints[0]) if len(checkpoints) == 1 else [str(c) for c in checkpoints]
    overlays = write_overlays(data, split, scenes, estimates, infos, out / "overlays", n_overlays)
    mj, md = write_reports(result, out, names)
    return result, {"metrics_json": mj, "metrics_md": md, "csv": csv, "overlays": overlays}


class PackTest:
    """A pack's test crops ready to score (GT visible boxes): its images, the _Model of each target object, and
    the targets, all of them or the first `n_targets` (a fixed subset: validation during training)."""

    def __init__(self, pack, n_targets: int | None = None):
        from .data import symmetry_transformations

        test = pack.meta["test"]
        if not test.get("n"):
            raise InputError(pack.path, "holds no test crops (packed with --test-split '')")
        self.pack, self.test = pack, test
        self.targets = test["targets"][:n_targets] if n_targets else test["targets"]
        self.images = {(im["scene_id"], im["im_id"]): (k, im) for k, im in enumerate(test["images"])}
        self.models = {}
        for o in sorted({t["obj_id"] for t in self.targets}):
            info = pack.models_info[o]
            self.models[o] = _Model(info, pack.mesh(o), symmetry_transformations(pack.object_model(o),
                                                                                  M.MAX_SYM_DISC_STEP),
                                    M.model_keypoints(info))
        self._wanted = {(t["scene_id"], t["im_id"]) for t in self.targets}

    def estimates(self, predictors, progress=True) -> list[dict]:
        jobs = {k: v for k, v in _pack_jobs(self.pack, predictors).items() if k in self._wanted}
        return _per_predictor(predictors, jobs, lambda p, mine: _run_on_windows(p, mine, self.images, progress))

    def score(self, estimates, vsd=True, progress=True) -> dict:
        pack, test = self.pack, self.test

        def view(scene_id, im_id, im_targets, want_depth):
            from .pack import test_depth

            k, im = self.images[(scene_id, im_id)]
            valid = _gt_valid(im["gts"], im["gt_info"], im_targets, visib_gt_min=-1.0)
            return _ImageView(scene_id, im_id, im["gts"], np.asarray(im["K"], np.float64).reshape(3, 3), valid,
                              im["width"], test_depth(pack, k) if want_depth else None)

        head = {"dataset": pack.meta["dataset"], "split": test["split"], "targets": test["targets_source"],
                "image_width": test["image_width"]}
        return score_estimates(head, self.targets, view, self.models, estimates, vsd, progress=progress)


def evaluate_pack(pack_path, checkpoint, out, method="reflow6d", device="cpu", vsd=True, progress=True,
                  runtime="auto") -> tuple[dict, dict]:
    """evaluate_checkpoint on a pack's test crops (reflow6d.pack: the GT visible boxes; no overlays, the pack holds
    no whole images). The same scores as from the folder, up to the crops (docs/MODEL.md, the pack)."""
    from .bop_results import results_filename, write_results
    from .pack import read_pack

    pack, out = read_pack(pack_path), Path(out)
    test = PackTest(pack)
    predictors = _predictors(_checkpoint_files(checkpoint), device, pack.models_info, pack.names, pack.path,
                             pack.path, runtime)
    estimates = test.estimates(predictors, progress)
    out.mkdir(parents=True, exist_ok=True)
    csv = write_results(out / results_filename(method, pack.meta["dataset"], test.test["split"]), estimates)
    result = test.score(estimates, vsd, progress)
    result.update(method=method, boxes=test.test["boxes"], pack=str(pack.path))
    files = [str(c) for c in _checkpoint_files(checkpoint)]
    result["checkpoint"] = files[0] if len(files) == 1 else files
    mj, md = write_reports(result, out, pack.names)
    return result, {"metrics_json": mj, "metrics_md": md, "csv": csv, "overlays": []}


def _pack_jobs(pack, predictors) -> dict:
    """{(scene_id, im_id): [(obj_id, box, (window, CropRecord))]} of the pack's test crops; the predictors must
    crop as the pack did (its input_res and pad_scale)."""
    from .pack import decode_rgb, piece, row_record

    made = pack.meta["config"]["data"]
    for p in predictors:
        if (p.cfg.data.input_res, p.cfg.data.pad_scale) != (made["input_res"], made["pad_scale"]):
            raise InputError(p.path, f"crops at input_res {p.cfg.data.input_res}, pad_scale {p.cfg.data.pad_scale}; "
                                     f"the pack {pack.path} holds crops at {made['input_res']}, {made['pad_scale']}")
    jobs: dict = {}
    rows, ids = pack["test_records"], pack["test_jobs"]
    for j in range(len(rows)):
        rec = row_record(rows[j])[0]
        window = decode_rgb(piece(pack["test_rgb"], pack["test_rgb_ends"], j))
        jobs.setdefault((int(ids[j, 0]), int(ids[j, 1])), []).append((rec.obj_id, rec.bbox, (window, rec)))
    return jobs


def _run_on_windows(predictor, jobs: dict, images: dict, progress=True) -> list[dict]:
    """run_predictor on a pack's windows: each box cropped from its window (timed, as predict times its crops)."""
    from tqdm import tqdm

    from .data import crop_for_inference
    from .model import input_normalisation

    cfg = predictor.cfg.data
    norm = input_normalisation(predictor.cfg.model)
    estimates = []
    for (scene_id, im_id), im_jobs in tqdm(sorted(jobs.items()), desc="predict", unit="img", disable=not progress):
        im = images[(scene_id, im_id)][1]
        K = np.asarray(im["K"], np.float64).reshape(3, 3)
        t0 = time.perf_counter()
        crops = [crop_for_inference(win, rec.bbox, cfg.input_res, cfg.pad_scale, norm,
                                    window=(rec.image_wh, rec.frame_scale, rec.frame_offset))
                 for _, _, (win, rec) in im_jobs]
        outs = predictor.predict_crops(crops, K, im_jobs[0][2][1].image_wh, [j[0] for j in im_jobs], t0)
        elapsed = time.perf_counter() - t0
        for (obj_id, _, _), o in zip(im_jobs, outs):
            estimates.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "score": float(o["score"]),
                              "R": np.asarray(o["R"], np.float64).reshape(3, 3),
                              "t": np.asarray(o["t"], np.float64).reshape(3), "time": elapsed})
    return estimates


def _checkpoint_files(checkpoint) -> list[Path]:
    checkpoints = [Path(c) for c in (checkpoint if isinstance(checkpoint, (list, tuple)) else [checkpoint])]
    for c in checkpoints:
        if not c.is_file():
            raise InputError(c, "checkpoint not found")
    return checkpoints


def _per_predictor(predictors, jobs: dict, run) -> list[dict]:
    """Each predictor run (`run(predictor, its jobs)`) on the jobs of its own objects; the estimates with their
    image's whole time."""
    runs = []
    for p in predictors:
        own = {int(o) for o in p.obj_ids}
        mine = {k: [j for j in v if j[0] in own] for k, v in jobs.items()}
        runs.append(run(p, {k: v for k, v in mine.items() if v}))
    return _same_time_per_image(runs)


def _same_time_per_image(runs: list[list[dict]]) -> list[dict]:
    """The estimates of every predictor's run, each carrying its image's whole time (BOP: the same on every row
    of an image): with one checkpoint per object, the sum of their times on that image."""
    total: dict = {}
    for estimates in runs:
        for key, t in {(e["scene_id"], e["im_id"]): e["time"] for e in estimates}.items():
            total[key] = total.get(key, 0.0) + t
    return [dict(e, time=total[(e["scene_id"], e["im_id"])]) for estimates in runs for e in estimates]


def _predictors(checkpoints, device, infos, names, infos_path, names_path, runtime="auto") -> list:
    """One Predictor per checkpoint, each checked against the dataset's objects (models_info entries `infos` read
    from `infos_path`, names from `names_path`); no object in two of them."""
    from .infer import Predictor

    predictors, seen = [], {}
    for c in checkpoints:
        p = Predictor.from_checkpoint(c, device=device, runtime=runtime)
        p.check_objects(infos, infos_path, names, names_path)
        for o in p.obj_ids:
            if int(o) in seen:
                raise InputError(c, f"object {o} is also in {seen[int(o)]}: give one checkpoint per object")
            seen[int(o)] = c
        predictors.append(p)
    return predictors


def box_folder(noise: float) -> str:
    """Subfolder of OUT for one --box-noise value when several are given."""
    return "gt_boxes" if not noise else f"box_noise_{noise:g}"


def box_comparison(rows: list[tuple[float, dict]]) -> str:
    """boxes.md: one row per --box-noise value [(noise, metrics)], pooled numbers (recalls in %)."""
    lines = ["Box settings compared (pooled over the dataset, recalls in %).", "",
             "| boxes | folder | boxes run | dropped | mean IoU with GT | AR | AR_MSSD | AR_MSPD | ADD(-S) 0.1d |",
             "|" + "---|" * 9]
    for noise, m in rows:
        b = m["boxes"]
        label = f"noise {noise:g}, seed {b['seed']}" if noise else "GT"
        lines.append(f"| {label} | {box_folder(noise)}/ | "
                     f"{b['n_boxes']} | {b['n_dropped']} | {_fmt(b['mean_iou_with_gt'])} | {_fmt(m['AR'], 1)} | "
                     f"{_fmt(m['AR_MSSD'], 1)} | {_fmt(m['AR_MSPD'], 1)} | {_fmt(m['ADD(-S)']['0.1'], 1)} |")
    return "\n".join(lines) + "\n"
