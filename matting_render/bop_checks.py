"""What the BOP reader (bop.py) checks in the numbers it reads, so that no command takes an inconsistent dataset
at its word: an intrinsic matrix of 9 finite numbers with positive focal lengths, a rotation that is one, a
finite translation, a models_info entry that describes the model file beside it. Each check raises one InputError
naming the file and the entry."""
from __future__ import annotations

import numpy as np

from .errors import InputError

ORTHO_TOL = 1e-3     # |R R^T - I| and |det R - 1| allowed (BOP files round R to about 1e-6..1e-8)


def _numbers(value, n: int, path, where: str, what: str) -> np.ndarray:
    what = f"{where}: {what}" if where else what
    try:
        a = np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(path, f"{what} must hold {n} numbers, got {value!r}") from None
    if a.size != n:
        raise InputError(path, f"{what} must hold {n} numbers, got {a.size}")
    if not np.isfinite(a).all():
        raise InputError(path, f"{what} holds a non-finite number: {a.tolist()}")
    return a


def check_K(value, path, where: str = "") -> np.ndarray:
    """cam_K (9 numbers, row-major) as 3x3: finite, fx and fy > 0, last row 0 0 1."""
    K = _numbers(value, 9, path, where, "cam_K").reshape(3, 3)
    pre = f"{where}: " if where else ""
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"{pre}focal lengths fx {K[0, 0]:g}, fy {K[1, 1]:g} must be > 0")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(path, f"{pre}cam_K is not an intrinsic matrix (last row {K[2].tolist()}, "
                               "expected [0, 0, 1])")
    return K


def check_R(value, path, where: str) -> np.ndarray:
    """cam_R_m2c (9 numbers) as 3x3, orthonormal with det +1."""
    R = _numbers(value, 9, path, where, "cam_R_m2c").reshape(3, 3)
    if np.abs(R @ R.T - np.eye(3)).max() > ORTHO_TOL or abs(np.linalg.det(R) - 1) > ORTHO_TOL:
        raise InputError(path, f"{where}: cam_R_m2c is not a rotation (not orthonormal with det 1)")
    return R


def check_t(value, path, where: str) -> np.ndarray:
    return _numbers(value, 3, path, where, "cam_t_m2c")


MODEL_EXTENT_TOL = 0.02   # of the diameter: models_info from models_eval (resampled) still matches models/


def check_model_info(info: dict, mesh, path, obj_id: int) -> dict:
    """A models_info entry against its mesh (mm): a finite positive diameter no smaller than the mesh's largest
    extent and no larger than its box diagonal; min_* and size_*, where given, the mesh's box. Catches an entry
    of another object or in other units (metres), which would scale every ADD threshold and the xyz targets."""
    where = f"obj_id {obj_id}"
    d = _numbers(info.get("diameter"), 1, path, where, "diameter")[0]
    if d <= 0:
        raise InputError(path, f"{where}: diameter {d:g} must be > 0")
    lo, hi = np.asarray(mesh.bounds, np.float64)
    size, tol = hi - lo, MODEL_EXTENT_TOL * d
    if not size.max() - tol <= d <= np.linalg.norm(size) + tol:
        raise InputError(path, f"{where}: diameter {d:g} mm does not describe the model file (its box is "
                               f"{' x '.join(f'{x:.4g}' for x in size)} mm): another object, or other units?")
    for axis, k in enumerate("xyz"):
        for key, value in ((f"min_{k}", lo[axis]), (f"size_{k}", size[axis])):
            if key in info and not abs(_numbers(info[key], 1, path, where, key)[0] - value) <= tol:
                raise InputError(path, f"{where}: {key} {info[key]:g} mm, but the model file's is {value:.4g} mm")
    return info
