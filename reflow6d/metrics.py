"""Pose errors with the BOP toolkit's definitions, names, signatures and units (bop_toolkit_lib.pose_error / misc).

All distances in mm, projections in px, rotation error in degrees. Poses are model-to-camera (R 3x3, t 3 in mm);
`pts` are model points (n, 3) in mm (the toolkit uses the vertices of the evaluation model); `syms` is the list of
{"R", "t"} from `get_symmetry_transformations`. The per-pose errors here are raw: normalisation by the diameter
(ADD/ADI/MSSD thresholds) and the 640 / image width scaling of MSPD happen in the scoring step (`normalise_errors`,
`match_poses`, `recall` at the end of this module), exactly where bop_toolkit's eval_calc_scores.py applies them.
"""
from __future__ import annotations

import math

import numpy as np

from matting_render import geometry


# ---------------------------------------------------------------------------------------------------- helpers
# bop_toolkit_lib.misc's transform_pts_Rt / project_pts, by bop_toolkit's names and argument order
def transform_pts(pts, R, t) -> np.ndarray:
    """x = R X + t for each row of pts (n, 3)."""
    return geometry.transform(pts, R, t)


def project_pts(pts, K, R, t) -> np.ndarray:
    """Pixel coordinates (n, 2) of model points; pixel centres at integers, exactly K @ x (OpenCV / BOP)."""
    return geometry.project_posed(K, R, t, pts)


def depth_to_dist(depth, K) -> np.ndarray:
    """Depth image (z, mm) -> distance image (length of the ray from the camera centre); 0 stays 0."""
    depth = np.asarray(depth, np.float64)
    K = np.asarray(K, np.float64)
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    ax = (xs - K[0, 2]) / K[0, 0]
    ay = (ys - K[1, 2]) / K[1, 1]
    return np.sqrt((ax * depth) ** 2 + (ay * depth) ** 2 + depth**2)


def _sym_arrays(syms) -> tuple[np.ndarray, np.ndarray]:
    Rs = np.stack([np.asarray(s["R"], np.float64).reshape(3, 3) for s in syms])
    ts = np.stack([np.asarray(s["t"], np.float64).reshape(3) for s in syms])
    return Rs, ts


def _sym_max_d2(pts, est, Rc, tc, project: bool) -> np.ndarray:
    """For each symmetric GT pose (Rc (s, 3, 3), tc (s, 3)): max over points of the squared distance to est."""
    s = len(Rc)
    # One BLAS product: (n, 3) @ (3, 3 s) -> every symmetric copy of every point.
    gt = (pts @ Rc.transpose(2, 0, 1).reshape(3, 3 * s)).reshape(-1, s, 3) + tc[None]
    if project:
        gt = gt[..., :2] / gt[..., 2:3]
    return ((gt - est[:, None, :]) ** 2).sum(-1).max(axis=0)


def _max_dist_over_syms(pts, R_e, t_e, R_g, t_g, syms, K=None, n_probe: int = 2048, chunk: int = 4) -> float:
    """min over symmetries S of max_i |f(P_e X_i) - f(P_g S X_i)|, f = identity (MSSD) or projection (MSPD).

    Exact branch and bound: the max over a subset of the points is a lower bound for each symmetry; symmetries
    are then evaluated on all points in the order of their bounds until no bound is below the best value.
    """
    pts = np.asarray(pts, np.float64)
    project = K is not None
    if project:
        K = np.asarray(K, np.float64).reshape(3, 3)
        est = project_pts(pts, K, R_e, t_e)
    else:
        est = transform_pts(pts, R_e, t_e)
    Rs, ts = _sym_arrays(syms)
    R_g = np.asarray(R_g, np.float64).reshape(3, 3)
    t_g = np.asarray(t_g, np.float64).reshape(3)
    Rc = R_g @ Rs                                            # (S, 3, 3): R_g R_sym
    tc = ts @ R_g.T + t_g                                    # (S, 3):    R_g t_sym + t_g
    if project:                                              # homogeneous image points: K (R X + t)
        Rc, tc = K @ Rc, tc @ K.T
    probe = np.unique(np.linspace(0, len(pts) - 1, min(n_probe, len(pts))).astype(np.int64))
    lower = np.concatenate([_sym_max_d2(pts[probe], est[probe], Rc[i:i + 64], tc[i:i + 64], project)
                            for i in range(0, len(Rc), 64)])
    order = np.argsort(lower, kind="stable")
    best = np.inf
    for i in range(0, len(order), chunk):
        sel = order[i:i + chunk]
        sel = sel[lower[sel] < best]
        if not len(sel):
            break
        best = min(best, float(_sym_max_d2(pts, est, Rc[sel], tc[sel], project).min()))
    return math.sqrt(best)


# ---------------------------------------------------------------------------------------------------- errors


def add(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD: mean distance between corresponding model points under the two poses (mm)."""
    return float(np.linalg.norm(transform_pts(pts, R_e, t_e) - transform_pts(pts, R_g, t_g), axis=1).mean())


def adi(R_e, t_e, R_g, t_g, pts) -> float:
    """ADI (ADD-S): mean distance from each GT-posed point to its nearest estimate-posed point (mm)."""
    pts_e = transform_pts(pts, R_e, t_e)
    pts_g = transform_pts(pts, R_g, t_g)
    try:
        from scipy import spatial
    except ImportError:   # the learner machine: the same nearest neighbours by brute force, in blocks
        return float(np.mean(np.concatenate([nearest_distances(pts_g[i:i + 1024], pts_e)
                                             for i in range(0, len(pts_g), 1024)])))
    d, _ = spatial.cKDTree(pts_e).query(pts_g, k=1)
    return float(d.mean())


def nearest_distances(queries, pts) -> np.ndarray:
    """Distance from each query point (q, 3) to its nearest point of pts (n, 3), by brute force (|q|^2 - 2 q.p +
    |p|^2 about the points' mean, where the cancellation costs no precision that matters)."""
    c = pts.mean(axis=0)
    queries, pts = queries - c, pts - c
    d2 = (queries ** 2).sum(1)[:, None] - 2 * queries @ pts.T + (pts ** 2).sum(1)[None]
    return np.sqrt(np.maximum(d2.min(axis=1), 0.0))


def mssd(R_e, t_e, R_g, t_g, pts, syms) -> float:
    """Maximum Symmetry-Aware Surface Distance (mm)."""
    return _max_dist_over_syms(pts, R_e, t_e, R_g, t_g, syms)


def mspd(R_e, t_e, R_g, t_g, K, pts, syms) -> float:
    """Maximum Symmetry-Aware Projection Distance (px, raw; scoring multiplies it by 640 / image width)."""
    return _max_dist_over_syms(pts, R_e, t_e, R_g, t_g, syms, K=K)


def re(R_e, R_g) -> float:
    """Rotation error: angle of R_e R_g^-1 in degrees."""
    R_e = np.asarray(R_e, np.float64).reshape(3, 3)
    R_g = np.asarray(R_g, np.float64).reshape(3, 3)
    c = float(0.5 * (np.trace(R_e @ np.linalg.inv(R_g)) - 1.0))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def te(t_e, t_g) -> float:
    """Translation error: Euclidean distance (mm)."""
    return float(np.linalg.norm(np.asarray(t_g, np.float64).reshape(3) - np.asarray(t_e, np.float64).reshape(3)))


def proj(R_e, t_e, R_g, t_g, K, pts) -> float:
    """Mean 2D distance of projected model points (px), Brachmann et al."""
    return float(np.linalg.norm(project_pts(pts, K, R_e, t_e) - project_pts(pts, K, R_g, t_g), axis=1).mean())


def vsd(R_e, t_e, R_g, t_g, depth_test, K, delta, taus, normalized_by_diameter, diameter, renderer,
        cost_type: str = "step") -> list[float]:
    """Visible Surface Discrepancy, one error per tau (bop19 visibility: missing test depth counts as visible).

    `renderer` is a mesh (trimesh / (vertices, faces)) or a callable (R, t, K, width, height) -> depth (mm).
    """
    h, w = np.asarray(depth_test).shape
    if callable(renderer):
        render = renderer
    else:
        from matting_render.depth_render import mesh_arrays, render_depth

        mesh = mesh_arrays(renderer)

        def render(R, t, K_, W, H):
            return render_depth(mesh, R, t, K_, W, H)

    depth_e = render(R_e, t_e, K, w, h)
    depth_g = render(R_g, t_g, K, w, h)
    return vsd_from_depths(depth_e, depth_g, depth_test, K, delta, taus, normalized_by_diameter, diameter,
                           cost_type)


def estimate_visib_mask(d_test, d_model, delta) -> np.ndarray:
    """bop19 visibility of a rendered distance image against the test distance image."""
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_model > 0)


def vsd_from_depths(depth_e, depth_g, depth_test, K, delta, taus, normalized_by_diameter, diameter,
                    cost_type: str = "step") -> list[float]:
    """VSD from already rendered depth images of the model at the estimated and the GT pose."""
    dist_test = depth_to_dist(depth_test, K)
    dist_g = depth_to_dist(depth_g, K)
    dist_e = depth_to_dist(depth_e, K)
    visib_g = estimate_visib_mask(dist_test, dist_g, delta)
    # The estimate is also visible where the GT is visible and the estimate has a surface (ECCVW'16, eq. 14).
    visib_e = estimate_visib_mask(dist_test, dist_e, delta) | (visib_g & (dist_e > 0))
    inter = visib_g & visib_e
    union_count = int((visib_g | visib_e).sum())
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_g[inter] - dist_e[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    if union_count == 0:
        return [1.0] * len(taus)
    errors = []
    for tau in taus:
        if cost_type == "step":
            costs = dists >= tau
        elif cost_type == "tlinear":
            costs = np.minimum(dists / tau, 1.0)
        else:
            raise ValueError(f"unknown VSD cost type {cost_type!r}")
        errors.append(float((np.sum(costs) + comp_count) / float(union_count)))
    return errors


# ---------------------------------------------------------------------------------------------------- symmetries


def get_symmetry_transformations(model_info: dict, max_sym_disc_step: float = 0.01) -> list[dict]:
    """The object's symmetry transformations as in bop_toolkit_lib.misc: list of {"R": 3x3, "t": 3x1 (mm)}.

    Discrete symmetries (models_info 4x4 row-major) plus the identity; each continuous symmetry (axis, offset)
    sampled at i * 2 pi / ceil(pi / max_sym_disc_step), i = 0.. (identity included); every discrete one composed
    with every continuous sample: R = R_c R_d, t = R_c t_d + t_c.
    """

    trans_disc = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for sym in model_info.get("symmetries_discrete", []) or []:
        m = np.asarray(sym, np.float64).reshape(4, 4)
        trans_disc.append({"R": m[:3, :3], "t": m[:3, 3].reshape(3, 1)})

    trans_cont = []
    for sym in model_info.get("symmetries_continuous", []) or []:
        axis = np.asarray(sym["axis"], np.float64)
        offset = np.asarray(sym["offset"], np.float64).reshape(3, 1)
        n = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / n
        for i in range(n):
            R = geometry.rotation_about(axis, i * step)
            trans_cont.append({"R": R, "t": -R @ offset + offset})

    if not trans_cont:
        return trans_disc
    return [{"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]} for d in trans_disc for c in trans_cont]


def is_symmetric(model_info: dict) -> bool:
    """True when models_info lists any discrete or continuous symmetry (ADD(-S) then uses ADI)."""
    return bool(model_info.get("symmetries_discrete")) or bool(model_info.get("symmetries_continuous"))


# ---------------------------------------------------------------------------------------------------- keypoints


def model_keypoints(model_info: dict) -> np.ndarray:
    """Keypoints (k, 3) mm: models_info["keypoints"] when given, else the 8 corners of the 3D box and its centre."""
    if model_info.get("keypoints"):
        return np.asarray(model_info["keypoints"], np.float64).reshape(-1, 3)
    lo = np.array([model_info["min_x"], model_info["min_y"], model_info["min_z"]], np.float64)
    size = np.array([model_info["size_x"], model_info["size_y"], model_info["size_z"]], np.float64)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    return np.vstack([lo + corners * size, lo + 0.5 * size])


def keypoint_mae(R_e, t_e, R_g, t_g, K, keypoints, syms=None) -> float:
    """Mean 2D distance (px) between projected keypoints at the two poses (the paper's keypoint MAE).

    With `syms`, the GT pose is first replaced by its symmetric version closest in this error, so a spin about a
    symmetry axis costs nothing (as MSSD/MSPD treat it).
    """
    kp_e = project_pts(keypoints, K, R_e, t_e)
    if not syms:
        return float(np.linalg.norm(kp_e - project_pts(keypoints, K, R_g, t_g), axis=1).mean())
    Rs, ts = _sym_arrays(syms)
    R_g = np.asarray(R_g, np.float64).reshape(3, 3)
    t_g = np.asarray(t_g, np.float64).reshape(3)
    gt = np.einsum("sij,nj->sni", R_g @ Rs, np.asarray(keypoints, np.float64)) + (ts @ R_g.T + t_g)[:, None, :]
    gt = gt @ np.asarray(K, np.float64).T
    gt = gt[..., :2] / gt[..., 2:3]
    return float(np.linalg.norm(kp_e[None] - gt, axis=-1).mean(axis=1).min())


def box_corners(model_info: dict) -> np.ndarray:
    """The 8 corners (8, 3) of the model's 3D bounding box, in the order used by `box_edges`."""
    return model_keypoints({k: v for k, v in model_info.items() if k != "keypoints"})[:8]


# Edges of the box from `box_corners` (corner index bits: x = 4, y = 2, z = 1).
BOX_EDGES = [(a, b) for a in range(8) for b in range(8) if a < b and (a ^ b).bit_count() == 1]


# ---------------------------------------------------------------------------------------------------- scoring
# BOP19 settings (scripts/eval_bop19_pose.py): n_top = -1, thresholds below, VSD delta 15 mm, taus in diameters.
VSD_DELTA = 15.0
VSD_TAUS = [round(x, 2) for x in np.arange(0.05, 0.51, 0.05)]
VSD_THRESHOLDS = [round(x, 2) for x in np.arange(0.05, 0.51, 0.05)]
MSSD_THRESHOLDS = [round(x, 2) for x in np.arange(0.05, 0.51, 0.05)]   # fractions of the diameter
MSPD_THRESHOLDS = [float(x) for x in np.arange(5, 51, 5)]               # px at a 640-px-wide image
ADDS_THRESHOLDS = [0.02, 0.05, 0.1]                                      # fractions of the diameter
MAX_SYM_DISC_STEP = 0.01


def normalise_error(kind: str, e: float, diameter: float, im_width: int) -> float:
    """The toolkit's scoring-time normalisation: ADD/ADI/MSSD by the diameter, MSPD by 640 / image width."""
    if kind in ("ad", "add", "adi", "mssd"):
        return e / diameter
    if kind == "mspd":
        return e * 640.0 / im_width
    return e


def overlapping_sphere_projections(radius: float, p1, p2) -> bool:
    """Approximate test whether the image discs of two bounding spheres (centres p1, p2 in the camera) overlap."""
    p1 = np.asarray(p1, np.float64).reshape(3)
    p2 = np.asarray(p2, np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    d = np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2])
    return bool(d < radius * (1.0 / p1[2] + 1.0 / p2[2]))


def match_poses(errs: list[dict], threshold: float, gt_valid: dict | None = None) -> list[dict]:
    """Greedy matching of one image's estimates of one object to its GT poses (bop_toolkit pose_matching).

    errs: [{"est_id", "score", "errors": {gt_id: error}}]. Estimates in order of decreasing score each take the
    unmatched valid GT with the lowest error strictly below `threshold`. Returns [{"est_id", "gt_id", "error"}].
    """
    matches, taken = [], set()
    for e in sorted(errs, key=lambda x: x["score"], reverse=True):
        best_gt, best = -1, threshold
        for gt_id, err in e["errors"].items():
            if (gt_valid is None or gt_valid.get(gt_id, False)) and gt_id not in taken and err < best:
                best_gt, best = gt_id, err
        if best_gt >= 0:
            taken.add(best_gt)
            matches.append({"est_id": e["est_id"], "gt_id": best_gt, "error": best})
    return matches


def recall(groups: list[dict], threshold: float) -> tuple[float, int, int]:
    """Pooled recall over (image, object) groups: (matched / targets, true positives, targets).

    Each group: {"errs": [...as match_poses...], "gt_valid": {gt_id: bool}}; targets = valid GT poses (n_top = -1).
    """
    tp = sum(len(match_poses(g["errs"], threshold, g["gt_valid"])) for g in groups)
    n = sum(sum(bool(v) for v in g["gt_valid"].values()) for g in groups)
    return (tp / float(n) if n else 0.0), tp, n


def average_recall(groups: list[dict], thresholds) -> float:
    """Mean of the pooled recalls over the thresholds (area under the recall curve, as BOP19)."""
    return float(np.mean([recall(groups, th)[0] for th in thresholds]))


def symmetry_transformations(model, max_sym_disc_step: float) -> list[dict]:
    """get_symmetry_transformations of an object (anything with .info; ObjectModel), the precomputed ones where
    `model.symmetries` holds them."""
    pre = getattr(model, "symmetries", {})
    if max_sym_disc_step in pre:
        return pre[max_sym_disc_step]
    return get_symmetry_transformations(model.info, max_sym_disc_step)
