"""Exact refraction through a glass sphere (two Snell refractions), the ground truth for renders and cross-checks."""
from __future__ import annotations

import numpy as np

from .geometry import pixel_rays


def refract(d: np.ndarray, n: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """Snell refraction of unit rays d at unit normals n facing against d; eta = n_from / n_to.

    Returns (direction, ok) where ok is False on total internal reflection.
    """
    cos_i = -np.sum(d * n, axis=-1, keepdims=True)
    k = 1.0 - eta**2 * (1.0 - cos_i**2)
    ok = k[..., 0] >= 0
    t = eta * d + (eta * cos_i - np.sqrt(np.clip(k, 0, None))) * n
    return t / np.linalg.norm(t, axis=-1, keepdims=True), ok


def _sphere_hits(o, d, c, r):
    """Near and far ray parameters of ray-sphere intersection (nan where missed)."""
    oc = o - c
    b = np.sum(oc * d, axis=-1)
    disc = b**2 - (np.sum(oc * oc, axis=-1) - r**2)
    s = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return -b - s, -b + s


def sphere_refraction(K, width: int, height: int, center, radius: float, ior: float, screen_depth: float):
    """Flow, valid and mask of a glass sphere in front of a screen plane at camera depth `screen_depth`.

    Returns flow (H, W, 2) float32 in pixels (q - p), valid (H, W) bool, mask (H, W) bool (the silhouette).
    Units of center / radius / screen_depth: any, but the same (mm in this project).
    """
    K = np.asarray(K, np.float64)
    c = np.asarray(center, np.float64)
    d0 = pixel_rays(K, width, height)
    origin = np.zeros_like(d0)
    t_in, _ = _sphere_hits(origin, d0, c, radius)
    mask = np.isfinite(t_in) & (t_in > 0)
    p1 = origin + d0 * np.nan_to_num(t_in)[..., None]
    n1 = (p1 - c) / radius
    d1, _ = refract(d0, n1, 1.0 / ior)
    # Second hit: the far intersection of the refracted ray from inside.
    _, t_out = _sphere_hits(p1, d1, c, radius)
    p2 = p1 + d1 * np.nan_to_num(t_out)[..., None]
    n2 = (p2 - c) / radius
    d2, ok = refract(d1, -n2, ior)
    s = (screen_depth - p2[..., 2]) / d2[..., 2]
    land = p2 + d2 * s[..., None]
    q = land @ K.T
    q = q[..., :2] / q[..., 2:3]
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    flow = np.stack([q[..., 0] - u, q[..., 1] - v], -1)
    valid = mask & ok & (s > 0) & np.isfinite(flow).all(-1)
    flow = np.where(valid[..., None], flow, 0.0).astype(np.float32)
    return flow, valid, mask


def fresnel_dielectric(cos_i: np.ndarray, eta: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance for incidence cosine cos_i > 0; eta = n_from / n_to (1 on TIR)."""
    sin_t2 = eta**2 * (1.0 - cos_i**2)
    cos_t = np.sqrt(np.clip(1.0 - sin_t2, 0, None))
    rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    rp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    return np.where(sin_t2 >= 1.0, 1.0, 0.5 * (rs**2 + rp**2))


def sphere_rho(K, width: int, height: int, center, radius: float, ior: float, screen_depth: float,
               screen_extent=None, max_bounces: int = 12) -> np.ndarray:
    """Exact attenuation of a glass sphere in front of a white screen (world black): every Fresnel branch
    (reflection and refraction at each interface, up to `max_bounces` internal reflections) is followed and the
    weights of branches that land on the screen are summed. screen_extent = ((u0, u1), (v0, v1)) in image pixels
    of the screen's edges (None: infinite). Returns (H, W); 1 outside the silhouette."""
    K = np.asarray(K, np.float64)
    c = np.asarray(center, np.float64)
    d0 = pixel_rays(K, width, height).reshape(-1, 3)
    o0 = np.zeros_like(d0)
    rho = np.ones(len(d0))
    t_in, _ = _sphere_hits(o0, d0, c, radius)
    hit = np.isfinite(t_in) & (t_in > 0)
    rho[hit] = 0.0

    def lands_on_screen(p, d):
        s = (screen_depth - p[:, 2]) / np.where(np.abs(d[:, 2]) > 1e-12, d[:, 2], np.nan)
        ok = (d[:, 2] > 0) & np.isfinite(s)
        if screen_extent is not None:
            q = (p + d * np.nan_to_num(s)[:, None]) @ K.T
            u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
            (u0, u1), (v0, v1) = screen_extent
            ok &= (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
        return ok

    idx = np.nonzero(hit)[0]
    p = d0[idx] * t_in[idx, None]
    n = (p - c) / radius
    d = d0[idx]
    cos_i = -np.sum(d * n, -1)
    F = fresnel_dielectric(cos_i, 1.0 / ior)
    refl = d + 2 * cos_i[:, None] * n     # the front reflection heads back into the (black) world
    rho[idx] += F * lands_on_screen(p, refl)
    d, _ = refract(d, n, 1.0 / ior)
    w = 1.0 - F
    for _ in range(max_bounces + 1):      # inside: hit the far wall, split into exit and internal reflection
        _, t_out = _sphere_hits(p, d, c, radius)
        p = p + d * t_out[:, None]
        n_in = -(p - c) / radius           # normal facing the ray, from inside
        cos_i = -np.sum(d * n_in, -1)
        F = fresnel_dielectric(cos_i, ior)
        d_out, ok = refract(d, n_in, ior)
        np.add.at(rho, idx, np.where(ok, w * (1 - F), 0.0) * lands_on_screen(p, d_out))
        d = d + 2 * cos_i[:, None] * n_in
        w = w * F
    return rho.reshape(height, width)
