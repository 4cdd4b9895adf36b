"""Pose geometry shared by data, model and losses: rot6d, allocentric <-> egocentric, SITE translation.

Every function takes torch tensors (batched over leading dims, differentiable) or numpy arrays (returned as
numpy float64). Frames and units follow ../shared/CONVENTIONS.md: OpenCV camera, x_cam = R x_model + t.
"""
from __future__ import annotations

import functools

import numpy as np
import torch


def _numpy_friendly(fn):
    """Run `fn` on torch tensors; when the first argument is numpy, convert all array args and return numpy."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if isinstance(args[0], torch.Tensor):
            return fn(*args, **kwargs)
        conv = [torch.tensor(np.asarray(a, dtype=np.float64)) if isinstance(a, (np.ndarray, list, tuple))
                else a for a in args]
        out = fn(*conv, **kwargs)
        return out.numpy() if isinstance(out, torch.Tensor) else out

    return wrapper


@_numpy_friendly
def rot6d_to_matrix(x):
    """(..., 6) -> (..., 3, 3). GDR-Net: columns x = norm(a1), z = norm(x cross a2), y = z cross x."""
    a1, a2 = x[..., 0:3], x[..., 3:6]
    bx = torch.nn.functional.normalize(a1, dim=-1)
    bz = torch.nn.functional.normalize(torch.cross(bx, a2, dim=-1), dim=-1)
    by = torch.cross(bz, bx, dim=-1)
    return torch.stack([bx, by, bz], dim=-1)


@_numpy_friendly
def matrix_to_rot6d(R):
    """(..., 3, 3) -> (..., 6): the first two columns (exact inverse of rot6d_to_matrix on rotations)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _view_rotation(t):
    """Rotation taking the optical axis (0, 0, 1) onto the ray to t, about their cross product. (..., 3, 3).

    Closed form R = I + [v]x + [v]x^2 / (1 + c), v = a x b, c = a . b: exact, smooth, no axis normalisation
    (so no 0/0 on the optical axis); c >= 0 after flipping t to the front.
    """
    b = torch.nn.functional.normalize(t, dim=-1)
    # a point behind the camera (an untrained network's z < 0) projects like its mirror: use the pixel's ray
    b = b * torch.where(b[..., 2:3] < 0, -1.0, 1.0).to(b.dtype)
    zero = torch.zeros_like(b[..., 0])
    vx, vy = -b[..., 1], b[..., 0]  # v = (0,0,1) x b = (-by, bx, 0)
    c = b[..., 2]
    K = torch.stack([torch.stack([zero, zero, vy], -1),
                     torch.stack([zero, zero, -vx], -1),
                     torch.stack([-vy, vx, zero], -1)], -2)
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(K.shape)
    return eye + K + (K @ K) / (1.0 + c)[..., None, None]


@_numpy_friendly
def allo_to_ego(R_allo, t):
    """Allocentric rotation (as seen looking straight at the object) -> egocentric camera-frame rotation."""
    return _view_rotation(t) @ R_allo


@_numpy_friendly
def ego_to_allo(R_ego, t):
    return _view_rotation(t).transpose(-1, -2) @ R_ego


@_numpy_friendly
def project(K, t):
    """Pinhole projection of camera-frame points (..., 3) with K (..., 3, 3) -> (..., 2) pixels (BOP frame)."""
    p = (K @ t[..., None])[..., 0]
    return p[..., :2] / p[..., 2:3]


@_numpy_friendly
def site_encode(t, K, crop_center, box_wh, crop_side, out_res):
    """Scale-invariant translation (GDR-Net): dx = (ox - cx) / bw, dy = (oy - cy) / bh, dz = tz / r,
    r = out_res / crop_side. t (..., 3), K (..., 3, 3), crop_center (..., 2), box_wh (..., 2), crop_side (...)."""
    o = project(K, t)
    d = (o - crop_center) / box_wh
    r = out_res / crop_side
    return torch.cat([d, (t[..., 2] / r)[..., None]], dim=-1)


@_numpy_friendly
def site_decode(site, K, crop_center, box_wh, crop_side, out_res):
    """Exact inverse of site_encode: centre ox = cx + dx bw, oy = cy + dy bh, z = dz r, t = z K^-1 (ox, oy, 1)."""
    o = crop_center + site[..., :2] * box_wh
    z = site[..., 2] * (out_res / crop_side)
    ones = torch.ones_like(o[..., :1])
    ray = (torch.linalg.inv(K) @ torch.cat([o, ones], dim=-1)[..., None])[..., 0]
    return ray * (z / ray[..., 2])[..., None]


@_numpy_friendly
def rotation_angle_deg(R_a, R_b):
    """matting_render.geometry.rotation_angle_deg in torch (that module imports scipy, which the learner machine
    lacks): angle (degrees) of R_a^T R_b, any leading dims, atan2 of its sine (the antisymmetric part) and cosine."""
    M = R_a.transpose(-1, -2) @ R_b
    w = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1) / 2
    cos = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.rad2deg(torch.atan2(torch.linalg.norm(w, dim=-1), cos))
