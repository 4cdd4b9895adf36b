"""BOP pose errors, symmetries, matching and recall: analytic answers and brute-force twins."""
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from matting_render.depth_render import render_depth
from matting_render.geometry import rotation_about
from reflow6d import metrics as M

RNG = np.random.default_rng(0)
K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def rand_pose(rng=RNG):
    return Rotation.random(random_state=rng).as_matrix(), np.array([rng.uniform(-50, 50), rng.uniform(-50, 50),
                                                                    rng.uniform(400, 800)])


def box_pts(n=300, rng=RNG):
    return rng.uniform([-40, -30, -20], [40, 30, 20], size=(n, 3))


def diameter(pts):
    return max(np.linalg.norm(pts - p, axis=1).max() for p in pts)


def ring_pts(n_per_ring=315, radius=30.0, heights=(-20.0, 0.0, 20.0)):
    """Points on circles about z at angles i 2 pi / n: invariant under the toolkit's sampled z rotations."""
    a = 2 * np.pi * np.arange(n_per_ring) / n_per_ring
    return np.vstack([np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, h)]) for h in heights])


CYL_INFO = {"diameter": 2 * math.hypot(30, 20), "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}


# ------------------------------------------------------------------------------------------ the tests


def test_gt_as_estimate_gives_zero_everywhere():
    pts = box_pts()
    R, t = rand_pose()
    syms = M.get_symmetry_transformations({}, 0.01)
    for e in (M.add(R, t, R, t, pts), M.adi(R, t, R, t, pts), M.mssd(R, t, R, t, pts, syms),
              M.mspd(R, t, R, t, K, pts, syms), M.te(t, t), M.proj(R, t, R, t, K, pts),
              M.keypoint_mae(R, t, R, t, K, pts[:9])):
        assert e == pytest.approx(0.0, abs=1e-9)
    assert M.re(R, R) == pytest.approx(0.0, abs=1e-5)   # acos near 1 loses half the digits


@pytest.mark.parametrize("k", [0.02, 0.1, 0.5, 1.7])
def test_translation_offset_of_k_diameters_gives_add_k_d(k):
    pts = box_pts(100)
    d = diameter(pts)
    R, t = rand_pose()
    direction = RNG.normal(size=3)
    t_e = t + k * d * direction / np.linalg.norm(direction)
    assert M.add(R, t_e, R, t, pts) == pytest.approx(k * d, rel=1e-12)
    assert M.te(t_e, t) == pytest.approx(k * d, rel=1e-12)
    assert M.mssd(R, t_e, R, t, pts, M.get_symmetry_transformations({}, 0.01)) == pytest.approx(k * d, rel=1e-12)


def test_rotation_about_continuous_symmetry_axis():
    pts = ring_pts()
    syms = M.get_symmetry_transformations(CYL_INFO, 0.01)
    R_g, t_g = rand_pose()
    spin = rotation_about([0, 0, 1], 37 * 2 * np.pi / 315)   # a sampled angle: exact symmetry
    R_e = R_g @ spin
    assert M.mssd(R_e, t_g, R_g, t_g, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert M.mspd(R_e, t_g, R_g, t_g, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert M.adi(R_e, t_g, R_g, t_g, pts) == pytest.approx(0.0, abs=1e-9)
    assert M.add(R_e, t_g, R_g, t_g, pts) > 10.0
    assert M.re(R_e, R_g) == pytest.approx(37 * 360 / 315, abs=1e-6)
    # Any other angle: at most half a sampling step, r pi / 315 <= 0.01 r, for points at radius r.
    R_e2 = R_g @ rotation_about([0, 0, 1], 1.2345)
    assert M.mssd(R_e2, t_g, R_g, t_g, pts, syms) < 0.01 * 30 * 1.01


def test_mspd_is_raw_pixels_and_scoring_scales_by_640_over_width():
    # A planar point set at constant depth Z shifted by dx in x moves every projection by fx dx / Z px.
    pts = np.column_stack([RNG.uniform(-30, 30, 50), RNG.uniform(-30, 30, 50), np.zeros(50)])
    t_g = np.array([0.0, 0.0, 500.0])
    t_e = t_g + [2.0, 0.0, 0.0]
    e = M.mspd(np.eye(3), t_e, np.eye(3), t_g, K, pts, M.get_symmetry_transformations({}, 0.01))
    assert e == pytest.approx(500.0 * 2.0 / 500.0, rel=1e-12)
    assert M.normalise_error("mspd", e, 123.0, 320) == pytest.approx(2 * e)
    assert M.normalise_error("mspd", e, 123.0, 1280) == pytest.approx(0.5 * e)
    assert M.normalise_error("mssd", 12.3, 123.0, 320) == pytest.approx(0.1)


# ------------------------------------------------------------------------------------------ VSD


def test_vsd_on_hand_made_depth_maps():
    # fx huge: distance images equal depth images to 1e-12, so the answer can be counted by hand.
    Kv = np.array([[1e7, 0, 1.5], [0, 1e7, 1.5], [0, 0, 1]])
    test = np.full((4, 4), 100.0)
    test[:, 0] = 0.0                                   # missing depth: visible under bop19
    gt = np.zeros((4, 4))
    gt[1:3, 0:2] = 100.0                               # 4 px, all visible
    est = np.zeros((4, 4))
    est[1:3, 1:3] = 110.0                              # 4 px, 10 mm behind, within delta = 15: visible
    est[0, 3] = 130.0                                  # 30 mm behind the test surface: hidden
    taus = [0.05, 0.2]
    e = M.vsd_from_depths(est, gt, test, Kv, 15.0, taus, True, 100.0)
    # union = 6 px (cols 0..2 of rows 1, 2), intersection = 2 px (col 1) with |100 - 110| / 100 = 0.1
    assert e[0] == pytest.approx((2 + 4) / 6)          # tau 0.05: both intersection pixels cost 1
    assert e[1] == pytest.approx(4 / 6)                # tau 0.2: only the 4 non-shared pixels cost
    assert M.vsd_from_depths(gt, gt, test, Kv, 15.0, taus, True, 100.0) == [0.0, 0.0]
    # Estimate occluded where the GT is visible still counts as visible (ECCVW'16 eq. 14).
    est2 = np.zeros((4, 4))
    est2[1:3, 0:2] = 140.0
    e2 = M.vsd_from_depths(est2, gt, test, Kv, 15.0, [0.5], True, 100.0)
    assert e2 == [pytest.approx(0.0)]                  # 40 mm / 100 mm = 0.4 < 0.5 everywhere on 4 shared px
    assert M.vsd_from_depths(np.zeros((4, 4)), np.zeros((4, 4)), test, Kv, 15.0, taus, True, 100.0) == [1.0, 1.0]
    # Not normalised: tau in mm.
    assert M.vsd_from_depths(est, gt, test, Kv, 15.0, [5.0, 20.0], False, 100.0) == pytest.approx([1.0, 4 / 6])


def test_vsd_with_mesh_renderer_gt_zero_and_shift_positive():
    box = trimesh.creation.box(extents=[40, 30, 20])
    Kc = np.array([[200.0, 0, 39.5], [0, 200.0, 29.5], [0, 0, 1]])
    R, t = rand_pose()
    t = np.array([0.0, 0.0, 300.0])
    depth = render_depth(box, R, t, Kc, 80, 60)
    assert M.vsd(R, t, R, t, depth, Kc, 15.0, M.VSD_TAUS, True, 53.85, box) == [0.0] * 10
    e = M.vsd(R, t + [0, 0, 30], R, t, depth, Kc, 15.0, M.VSD_TAUS, True, 53.85, box)
    assert all(x > 0 for x in e) and e == sorted(e, reverse=True)


# ------------------------------------------------------------------------------------------ symmetries


def test_symmetry_transformations_like_the_toolkit():
    assert len(M.get_symmetry_transformations({}, 0.01)) == 1
    cont = M.get_symmetry_transformations(CYL_INFO, 0.01)
    n = math.ceil(math.pi / 0.01)
    assert n == 315 and len(cont) == n
    assert np.allclose(cont[0]["R"], np.eye(3)) and np.allclose(cont[0]["t"], 0)
    assert np.allclose(cont[1]["R"], rotation_about([0, 0, 1], 2 * np.pi / n))
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[:3, 3] = [0, 0, 4.0]
    info = {"symmetries_discrete": [flip.ravel().tolist()],
            "symmetries_continuous": [{"axis": [0, 0, 2.0], "offset": [1.0, 2.0, 0]}]}
    syms = M.get_symmetry_transformations(info, 0.05)
    n = math.ceil(math.pi / 0.05)
    assert len(syms) == 2 * n
    # Order and composition: discrete outer, continuous inner; R = R_c R_d, t = R_c t_d + t_c.
    Rc = rotation_about([0, 0, 1], 3 * 2 * np.pi / n)
    off = np.array([[1.0], [2.0], [0.0]])
    s = syms[n + 3]
    assert np.allclose(s["R"], Rc @ flip[:3, :3])
    assert np.allclose(s["t"], Rc @ flip[:3, 3:4] + (-Rc @ off + off))
    for s in syms:
        assert np.allclose(s["R"] @ s["R"].T, np.eye(3)) and s["t"].shape == (3, 1)
    # The axis passes through the offset: the offset point is fixed by every continuous sample.
    for s in syms[:n]:
        assert np.allclose(s["R"] @ off + s["t"], off)


# ------------------------------------------------------------------------------------------ twins


def brute_add(R_e, t_e, R_g, t_g, pts):
    return np.mean([np.linalg.norm((R_e @ p + t_e) - (R_g @ p + t_g)) for p in pts])


def brute_adi(R_e, t_e, R_g, t_g, pts):
    pe = [R_e @ p + t_e for p in pts]
    return np.mean([min(np.linalg.norm(R_g @ p + t_g - q) for q in pe) for p in pts])


def brute_mssd(R_e, t_e, R_g, t_g, pts, syms, K_=None):
    best = np.inf
    for s in syms:
        Rs, ts = R_g @ s["R"], R_g @ s["t"].ravel() + t_g
        worst = 0.0
        for p in pts:
            a, b = R_e @ p + t_e, Rs @ p + ts
            if K_ is not None:
                a, b = (K_ @ a)[:2] / a[2], (K_ @ b)[:2] / b[2]
            worst = max(worst, np.linalg.norm(a - b))
        best = min(best, worst)
    return best


def test_vectorised_errors_agree_with_brute_force_on_random_poses():
    info = {"symmetries_discrete": [np.diag([-1.0, -1.0, 1.0, 1.0]).ravel().tolist()],
            "symmetries_continuous": [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]}
    syms = M.get_symmetry_transformations(info, 0.3)
    for _ in range(5):
        pts = box_pts(40)
        (R_e, t_e), (R_g, t_g) = rand_pose(), rand_pose()
        assert M.add(R_e, t_e, R_g, t_g, pts) == pytest.approx(brute_add(R_e, t_e, R_g, t_g, pts), rel=1e-12)
        assert M.adi(R_e, t_e, R_g, t_g, pts) == pytest.approx(brute_adi(R_e, t_e, R_g, t_g, pts), rel=1e-12)
        assert M.mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(
            brute_mssd(R_e, t_e, R_g, t_g, pts, syms), rel=1e-12)
        assert M.mspd(R_e, t_e, R_g, t_g, K, pts, syms) == pytest.approx(
            brute_mssd(R_e, t_e, R_g, t_g, pts, syms, K), rel=1e-10)
        ang = np.degrees(Rotation.from_matrix(R_e @ R_g.T).magnitude())
        assert M.re(R_e, R_g) == pytest.approx(ang, abs=1e-6)
        assert M.adi(R_e, t_e, R_g, t_g, pts) <= M.add(R_e, t_e, R_g, t_g, pts) + 1e-12


def test_keypoints_box_corners_and_centre():
    info = {"min_x": -4.0, "min_y": -3.0, "min_z": -2.0, "size_x": 8.0, "size_y": 6.0, "size_z": 4.0}
    kp = M.model_keypoints(info)
    assert kp.shape == (9, 3) and np.allclose(kp[8], 0) and np.allclose(np.abs(kp[:8]), [4, 3, 2])
    assert len(M.BOX_EDGES) == 12
    assert np.allclose(M.model_keypoints({**info, "keypoints": [[1, 2, 3]]}), [[1, 2, 3]])
    # A 2-px shift of every keypoint gives a 2-px MAE.
    t = np.array([0.0, 0.0, 500.0])
    assert M.keypoint_mae(np.eye(3), t + [2, 0, 0], np.eye(3), t, K, kp[8:]) == pytest.approx(2.0)
    pts = ring_pts()
    syms = M.get_symmetry_transformations(CYL_INFO, 0.01)
    spin = rotation_about([0, 0, 1], 10 * 2 * np.pi / 315)
    assert M.keypoint_mae(spin, t, np.eye(3), t, K, pts[:5], syms) == pytest.approx(0.0, abs=1e-9)
    assert M.keypoint_mae(spin, t, np.eye(3), t, K, pts[:5]) > 1.0


# ------------------------------------------------------------------------------------------ matching, recall


def test_greedy_matching_by_score_strictly_below_threshold():
    errs = [{"est_id": 0, "score": 0.9, "errors": {0: 0.5, 1: 0.05}},
            {"est_id": 1, "score": 0.8, "errors": {0: 0.08, 1: 0.01}},
            {"est_id": 2, "score": 0.1, "errors": {0: 0.02, 1: 0.02}}]
    m = M.match_poses(errs, 0.1)
    # est 0 (highest score) takes GT 1 (its lowest error below 0.1); est 1 then takes GT 0; est 2 gets nothing.
    assert [(x["est_id"], x["gt_id"]) for x in m] == [(0, 1), (1, 0)]
    # Strictly below: an error equal to the threshold does not match.
    assert M.match_poses([{"est_id": 0, "score": 1, "errors": {0: 0.1}}], 0.1) == []
    # Invalid GTs are never matched.
    assert M.match_poses(errs, 0.1, {0: True, 1: False})[0]["gt_id"] == 0


def test_recall_pooled_over_groups():
    g1 = {"errs": [{"est_id": 0, "score": 1, "errors": {0: 0.01}}], "gt_valid": {0: True}}
    g2 = {"errs": [], "gt_valid": {0: True, 1: True}}                 # no estimate: two missed targets
    g3 = {"errs": [{"est_id": 5, "score": 1, "errors": {0: 0.3, 1: 0.2}}], "gt_valid": {0: True, 1: False}}
    assert M.recall([g1, g2, g3], 0.1) == (pytest.approx(1 / 4), 1, 4)
    assert M.recall([g1, g2, g3], 0.35) == (pytest.approx(2 / 4), 2, 4)
    assert M.average_recall([g1, g2, g3], [0.1, 0.35]) == pytest.approx(0.375)
    assert M.overlapping_sphere_projections(10, [0, 0, 100], [5, 0, 100])
    assert not M.overlapping_sphere_projections(10, [0, 0, 100], [50, 0, 100])


def test_pruned_mssd_mspd_equal_the_full_search_on_large_point_sets():
    # More points than the branch-and-bound probe (2048): the exact result must equal the exhaustive one.
    pts = box_pts(5000)
    syms = M.get_symmetry_transformations(CYL_INFO, 0.05)
    Rs = np.stack([s["R"] for s in syms])
    ts = np.stack([s["t"].ravel() for s in syms])
    for _ in range(3):
        (R_e, t_e), (R_g, t_g) = rand_pose(), rand_pose()
        t_e = t_g + RNG.normal(size=3) * 5
        est = pts @ R_e.T + t_e
        gt = np.einsum("sij,nj->sni", R_g @ Rs, pts) + (ts @ R_g.T + t_g)[:, None]
        full_3d = np.linalg.norm(gt - est[None], axis=-1).max(1).min()
        pe = est @ K.T
        pg = gt @ K.T
        full_2d = np.linalg.norm(pg[..., :2] / pg[..., 2:] - (pe[:, :2] / pe[:, 2:])[None], axis=-1).max(1).min()
        assert M.mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(full_3d, rel=1e-12)
        assert M.mspd(R_e, t_e, R_g, t_g, K, pts, syms) == pytest.approx(full_2d, rel=1e-12)
