"""Camera and rotation geometry in numpy, the one implementation every stage uses (torch twins for the network
live in reflow6d.geometry).

Conventions (../shared/CONVENTIONS.md): OpenCV camera, pose model-to-camera `x = R X + t`, pixel (u, v) =
(column, row) with the centre of the top-left pixel at (0, 0), exactly as `K @ x` gives it.
"""
from __future__ import annotations

import numpy as np


def transform(X, R, t) -> np.ndarray:
    """x = R X + t for each row of X (n, 3)."""
    X = np.asarray(X, np.float64)
    return X @ np.asarray(R, np.float64).reshape(3, 3).T + np.asarray(t, np.float64).reshape(1, 3)


def project(K, X) -> np.ndarray:
    """Pixel coordinates (n, 2) of camera-frame points X (n, 3): (K X)[:2] / (K X)[2]."""
    uvw = np.asarray(X, np.float64) @ np.asarray(K, np.float64).reshape(3, 3).T
    return uvw[:, :2] / uvw[:, 2:3]


def project_posed(K, R, t, X) -> np.ndarray:
    """Pixel coordinates (n, 2) of model points X (n, 3) at pose (R, t)."""
    return project(K, transform(X, R, t))


def pixel_rays(K, width: int, height: int) -> np.ndarray:
    """Unit ray directions (H, W, 3) through every pixel centre: K^-1 (u, v, 1), normalised."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(np.asarray(K, np.float64).reshape(3, 3)).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rotation (3, 3) by `angle` (rad) about the direction of `axis` (any length but zero)."""
    from scipy.spatial.transform import Rotation  # here: the learner machine imports this module without scipy

    a = np.asarray(axis, np.float64).reshape(3)
    return Rotation.from_rotvec(a / np.linalg.norm(a) * angle).as_matrix()


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """n rotations (n, 3, 3) uniform on SO(3): normalised Gaussian quaternions, drawn (w, x, y, z) per row."""
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=(n, 4))
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()    # scipy wants (x, y, z, w)


def rotation_angle_deg(R_a, R_b) -> np.ndarray:
    """Angle (degrees) of R_a^T R_b, any leading dims: atan2 of its sine (the antisymmetric part) and cosine (the
    trace). The arccos of the trace alone reads 0.03 deg between two float32 copies of one rotation."""
    R_a, R_b = np.asarray(R_a, np.float64), np.asarray(R_b, np.float64)
    M = np.swapaxes(R_a, -1, -2) @ R_b
    w = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1) / 2
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arctan2(np.linalg.norm(w, axis=-1), cos))
