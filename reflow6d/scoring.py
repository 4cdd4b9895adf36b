"""BOP scoring of pose estimates (the core of `reflow6d evaluate`): what bop_toolkit's eval_bop19_pose.py computes
(n_top = -1, VSD delta 15 mm, taus and thresholds 0.05..0.50 d, MSSD 0.05..0.50 d, MSPD 5..50 px at 640 px width,
greedy matching by score, recall pooled over the dataset), plus ADD(-S) accuracy at 0.02 / 0.05 / 0.1 d, rotation /
translation error statistics and the keypoint MAE.

`evaluate_estimates` takes estimates as plain data (dicts with scene_id, im_id, obj_id, score, R, t, time) and a
dataset split read through `matting_render.bop`; `score_estimates` takes what a folder or a pack provides. No click
or scipy here: the learner machine imports this module.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from matting_render import bop
from matting_render.errors import InputError
from matting_render.io import read_image

from . import metrics as M

KINDS = ("mssd", "mspd", "ad", "add", "adi", "te")   # the per-GT errors scored besides VSD

# ------------------------------------------------------------------------------------------------- dataset


def load_targets(dataset_dir, split, scenes, targets_filename=bop.TARGETS_FILE) -> tuple[list, str]:
    """BOP targets [{scene_id, im_id, obj_id, inst_count}]: the targets file for split 'test' when it exists,
    else derived from the GT as BOP derives it (instances with visib_fract >= 0.1). `scenes`: bop.read_split."""
    targets = bop.read_targets(dataset_dir, targets_filename) if split == "test" else None
    if targets is not None:
        targets = [t for t in targets if t["scene_id"] in scenes]
        if not targets:   # a metric over zero items is not 0: refused before anything runs or is written
            raise InputError(Path(dataset_dir) / targets_filename, f"no targets in the scenes of split {split}: "
                                                                   "nothing to score")
        return targets, str(Path(dataset_dir) / targets_filename)
    targets = [t for scene_id, sc in scenes.items() for t in bop.derive_targets(scene_id, sc.gt, sc.gt_info)]
    if not targets:
        raise InputError(Path(dataset_dir) / split, f"no targets (GT instances with visib_fract >= "
                                                    f"{bop.TARGET_MIN_VISIB}): nothing to score")
    return targets, f"derived from scene_gt_info (visib_fract >= {bop.TARGET_MIN_VISIB})"


def gt_pose(gt: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(gt["cam_t_m2c"], np.float64).reshape(3)


def image_width(camera: dict) -> int | None:
    """Image width from camera.json (as bop.read_camera gives it), None when it has none."""
    w = camera.get("width")
    return int(w) if w else None


def gt_valid(gts, infos, im_targets: dict, visib_gt_min: float) -> list[bool]:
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
class ScoringModel:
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
class ImageView:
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


def _load_models(dataset_dir, obj_ids, max_sym_disc_step) -> dict[int, ScoringModel]:
    """What scoring needs of each target object: models_info entry, mesh arrays, symmetries, keypoints."""
    infos = bop.read_models_info(dataset_dir)
    out = {}
    for o in obj_ids:
        info, mesh = bop.read_model_and_info(dataset_dir, infos, o)
        arrays = (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
        out[o] = ScoringModel(info, arrays, M.get_symmetry_transformations(info, max_sym_disc_step),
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


def image_view(scene: bop.Scene, im_id: int, im_targets: dict, camera: dict, width: int | None,
                want_depth: bool, visib_gt_min: float) -> ImageView:
    """The image's view for scoring; its depth is read when VSD is wanted or the width is unknown."""
    gts = scene.gt.get(im_id)
    if gts is None:
        raise InputError(scene.json_path("scene_gt"), f"no GT for image {im_id} listed in the targets")
    K = scene.K(im_id)
    valid = gt_valid(gts, scene.gt_info.get(im_id, []), im_targets, visib_gt_min)
    depth = _read_depth(scene, im_id, camera) if want_depth or width is None else None
    if width is None:
        width = depth.shape[1] if depth is not None else read_image(bop.image_path(scene.dir, "rgb", im_id)).shape[1]
    return ImageView(scene.scene_id, im_id, gts, K, valid, width, depth if want_depth else None)


def _pose_errors(R_e, t_e, R_g, t_g, K, model: ScoringModel) -> tuple[dict, dict]:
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


def _render(image: ImageView, key, model: ScoringModel, R, t) -> np.ndarray:
    """Depth render (mm) of the model at (R, t) in the image, once per key."""
    from matting_render.depth_render import render_depth

    if key not in image.renders:
        h, w = image.depth.shape
        image.renders[key] = render_depth(model.mesh, R, t, image.K, w, h)
    return image.renders[key]


def _vsd_errors(image: ImageView, model: ScoringModel, est_id: int, R_e, t_e, g: int, vsd_delta, vsd_taus) -> list:
    """VSD (one error per tau) of estimate `est_id` against GT `g` of the image."""
    R_g, t_g = gt_pose(image.gts[g])
    if not M.overlapping_sphere_projections(0.5 * model.diameter, t_e, t_g):
        return [1.0] * len(vsd_taus)
    depth_e = _render(image, ("est", est_id), model, R_e, t_e)
    depth_g = _render(image, ("gt", g), model, R_g, t_g)
    return M.vsd_from_depths(depth_e, depth_g, image.depth, image.K, vsd_delta, vsd_taus, True, model.diameter)


def _score_estimate(image: ImageView, model: ScoringModel, est_id: int, est: dict, gt_ids: list, vsd_delta,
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


def _score_object(scores: _Scores, image: ImageView, obj_id: int, candidates: list, model: ScoringModel, vsd_delta,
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


def _pair_records(image: ImageView, obj_id: int, gt_valid: dict, errs: dict, stats: dict,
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
    width = image_width(camera)

    def view(scene_id, im_id, im_targets, want_depth):
        return image_view(scenes[scene_id], im_id, im_targets, camera, width, want_depth, visib_gt_min)

    head = {"dataset": dataset_dir.name, "split": split, "targets": targets_source, "image_width": width}
    return score_estimates(head, targets, view, models, estimates, vsd, vsd_delta, vsd_taus, max_sym_disc_step,
                           visib_gt_min, progress)


def score_estimates(head: dict, targets: list, view, models: dict, estimates: list[dict], vsd: bool = True,
                    vsd_delta: float = M.VSD_DELTA, vsd_taus=M.VSD_TAUS, max_sym_disc_step: float = M.MAX_SYM_DISC_STEP,
                    visib_gt_min: float = -1.0, progress: bool = True) -> dict:
    """evaluate_estimates from what it read: `head` (dataset, split, targets, image_width of the result), the
    targets, `view(scene_id, im_id, im_targets, want_depth)` -> ImageView of a target image, and the ScoringModel of
    each target object (`models`). A dataset folder or a pack (reflow6d.pack) provides them."""
    from matting_render.progress import bar

    by_key = _estimates_by_key(estimates)
    scores = _Scores({k: [] for k in KINDS}, [[] for _ in vsd_taus])
    have_vsd = vsd          # turns False at the first image without a depth file
    items = sorted(_targets_by_image(targets).items())
    for (scene_id, im_id), im_targets in bar(items, progress, desc="evaluate", unit="img"):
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
