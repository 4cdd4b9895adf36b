"""rot6d, allocentric/egocentric and SITE round trips (torch and numpy), and analytic cases."""
import numpy as np
import torch

from matting_render.geometry import random_rotations, rotation_about
from reflow6d import geometry as g


def _rots(n, seed=0):
    return random_rotations(n, np.random.default_rng(seed))


def test_rot6d_round_trip_float64_and_float32():
    R = _rots(200)
    assert np.abs(g.rot6d_to_matrix(g.matrix_to_rot6d(R)) - R).max() < 1e-12
    Rt = torch.as_tensor(R, dtype=torch.float32)
    assert (g.rot6d_to_matrix(g.matrix_to_rot6d(Rt)) - Rt).abs().max() < 1e-5


def test_rot6d_of_arbitrary_vectors_is_a_rotation_with_first_column_along_a1():
    x = np.random.default_rng(1).normal(size=(100, 6))
    R = g.rot6d_to_matrix(x)
    assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-12
    a1 = x[:, :3] / np.linalg.norm(x[:, :3], axis=1, keepdims=True)
    assert np.abs(R[:, :, 0] - a1).max() < 1e-12


def test_allo_ego_round_trip():
    rng = np.random.default_rng(2)
    R = _rots(100)
    t = np.c_[rng.uniform(-300, 300, (100, 2)), rng.uniform(200, 2000, 100)]
    assert np.abs(g.ego_to_allo(g.allo_to_ego(R, t), t) - R).max() < 1e-12
    Rt, tt = torch.as_tensor(R, dtype=torch.float32), torch.as_tensor(t, dtype=torch.float32)
    assert (g.allo_to_ego(g.ego_to_allo(Rt, tt), tt) - Rt).abs().max() < 1e-5


def test_allo_is_identity_on_axis_and_a_y_rotation_off_axis():
    R = _rots(1)[0]
    assert np.abs(g.allo_to_ego(R, np.array([0.0, 0.0, 500.0])) - R).max() < 1e-15
    # object at (x, 0, z): the view rotation turns the optical axis toward it, about +y by atan2(x, z)
    x, z = 300.0, 400.0
    expect = rotation_about([0, 1, 0], np.arctan2(x, z))
    assert np.abs(g.allo_to_ego(np.eye(3), np.array([x, 0.0, z])) - expect).max() < 1e-12
    # and it maps the optical axis onto the ray to the object
    assert np.allclose(expect @ [0, 0, 1], np.array([x, 0, z]) / 500.0)


def test_allocentric_rotation_is_the_pose_seen_by_a_camera_turned_toward_the_object():
    """The allocentric rotation is the object's rotation in a virtual camera turned (by Rv) to look straight at
    it: Rv^T (R_ego X + t) = R_allo X + (0, 0, |t|) for every model point X. The opposite convention
    (R_allo = Rv R_ego) fails it off the axis."""
    rng = np.random.default_rng(7)
    X = rng.normal(size=(50, 3)) * 40
    for R_ego in _rots(5, seed=4):
        t = np.array([rng.uniform(-300, 300), rng.uniform(-200, 200), rng.uniform(400, 900)])
        Rv = g.allo_to_ego(np.eye(3), t)
        R_allo = g.ego_to_allo(R_ego, t)
        seen = (X @ R_ego.T + t) @ Rv
        assert np.abs(seen - (X @ R_allo.T + [0, 0, np.linalg.norm(t)])).max() < 1e-9
        wrong = X @ (Rv @ R_ego).T + [0, 0, np.linalg.norm(t)]
        assert np.abs(seen - wrong).max() > 1.0


def test_site_round_trip_and_centre_case():
    rng = np.random.default_rng(3)
    n = 50
    K = np.broadcast_to(np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]]), (n, 3, 3))
    t = np.c_[rng.uniform(-200, 200, (n, 2)), rng.uniform(300, 1500, n)]
    centre = rng.uniform(50, 500, (n, 2))
    box = rng.uniform(20, 200, (n, 2))
    side = rng.uniform(30, 300, n)
    s = g.site_encode(t, K, centre, box, side, 64)
    assert np.abs(g.site_decode(s, K, centre, box, side, 64) - t).max() < 1e-9
    st = g.site_encode(*(torch.tensor(a, dtype=torch.float32) for a in (t, K, centre, box, side)), 64)
    back = g.site_decode(st, *(torch.tensor(a, dtype=torch.float32) for a in (K, centre, box, side)), 64)
    assert ((back - torch.as_tensor(t)).abs() / torch.as_tensor(t).abs().max()).max() < 1e-5
    # an object projecting onto the crop centre has dx = dy = 0 and dz = tz * side / out_res
    o = g.project(K[0], t[0])
    s0 = g.site_encode(t[0], K[0], o, box[0], side[0], 64)
    assert np.abs(s0[:2]).max() < 1e-12 and np.isclose(s0[2], t[0, 2] * side[0] / 64)


def test_rotation_angle_is_exact_near_zero_and_at_half_turns():
    from matting_render.geometry import rotation_about, rotation_angle_deg

    R = rotation_about([1.0, 2.0, 3.0], 0.7)
    assert rotation_angle_deg(R, R.astype(np.float32)) < 1e-4        # the arccos of the trace read 0.03 deg
    for deg in (1e-3, 37.0, 90.0, 179.0, 180.0):
        assert np.isclose(rotation_angle_deg(R, R @ rotation_about([0, 1, 1], np.radians(deg))), deg, atol=1e-6)
    assert rotation_angle_deg(np.stack([R, R]), np.stack([R, R.T])).shape == (2,)
