"""Exact refraction through glass solids (two Snell refractions), the ground truth for renders and cross-checks:
a sphere, and convex solids with flat faces or sharp edges (a box, a capped cylinder), where shading normals must
stay flat on each face and split at the edges."""
from __future__ import annotations

import numpy as np

from ..geometry import pixel_rays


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
    flow, valid = _screen_flow(K, p2, d2, mask & ok, screen_depth)
    return flow, valid, mask


def _screen_flow(K, p, d, ok, screen_depth: float):
    """Flow (H, W, 2) float32 and valid of exit rays p + s d (camera frame) landing on the screen z = screen_depth.
    Returned as the tuple (flow, valid); flow is 0 where not valid."""
    height, width = ok.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (screen_depth - p[..., 2]) / d[..., 2]
        q = (p + d * s[..., None]) @ K.T
        q = q[..., :2] / q[..., 2:3]
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    flow = np.stack([q[..., 0] - u, q[..., 1] - v], -1)
    valid = ok & (s > 0) & np.isfinite(flow).all(-1)
    return np.where(valid[..., None], flow, 0.0).astype(np.float32), valid


# ------------------------------------------------------------------------- convex solids with flat faces and edges
def plate_shift(thickness, incidence, ior: float):
    """Lateral displacement of a ray through parallel faces `thickness` apart at incidence angle `incidence`
    (rad, scalar or array): it leaves parallel to itself, shifted by d sin(theta - theta_t) / cos(theta_t)."""
    theta_t = np.arcsin(np.sin(incidence) / ior)
    return thickness * np.sin(incidence - theta_t) / np.cos(theta_t)


def plate_flow(K, width: int, height: int, normal, thickness: float, ior: float, screen_depth: float):
    """Flow (H, W, 2) float32 through an unbounded plate of parallel faces (unit `normal`, camera frame) between the
    camera and the screen: each ray keeps its direction d and moves `plate_shift` towards the inner normal, in the
    plane of d and the normal. Where it lands does not depend on where the plate stands."""
    K = np.asarray(K, np.float64)
    d = pixel_rays(K, width, height)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    inner = n * np.sign(d @ n)[..., None]                      # the normal along the ray's way in
    cos_i = np.clip(d @ n * np.sign(d @ n), -1.0, 1.0)
    u = inner - cos_i[..., None] * d                           # its part across the ray (length sin theta)
    length = np.linalg.norm(u, axis=-1, keepdims=True)
    u = np.divide(u, length, out=np.zeros_like(u), where=length > 0)
    shift = plate_shift(thickness, np.arccos(cos_i), ior)[..., None] * u
    flow, _ = _screen_flow(K, shift, d, np.ones((height, width), bool), screen_depth)
    return flow


def _slab(o, d, axis: int, lo: float, hi: float):
    """Near / far parameters and outward normals of rays o + s d with the slab lo <= x_axis <= hi."""
    e = np.zeros(3)
    e[axis] = 1.0
    oa, da = o[..., axis], d[..., axis]
    inside = (oa >= lo) & (oa <= hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo, t_hi = (lo - oa) / da, (hi - oa) / da
    near = np.where(da != 0, np.minimum(t_lo, t_hi), np.where(inside, -np.inf, np.inf))
    far = np.where(da != 0, np.maximum(t_lo, t_hi), np.where(inside, np.inf, -np.inf))
    side = np.sign(da)[..., None] * e           # the far plane faces along d, the near one against it
    return near, -side, far, side


def _cylinder(o, d, radius: float):
    """Near / far parameters and outward normals of rays with the infinite cylinder x^2 + y^2 <= r^2."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - radius**2
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.where(b * b - a * c >= 0, b * b - a * c, np.nan))
        near, far = (-b - root) / a, (-b + root) / a
    parallel = a == 0                          # along the axis: inside or outside for ever
    near = np.where(parallel, np.where(c <= 0, -np.inf, np.inf), np.nan_to_num(near, nan=np.inf))
    far = np.where(parallel, np.where(c <= 0, np.inf, -np.inf), np.nan_to_num(far, nan=-np.inf))

    def normal(s):
        p = o + d * np.where(np.isfinite(s), s, 0.0)[..., None]
        return np.stack([p[..., 0], p[..., 1], np.zeros_like(s)], -1) / radius
    return near, normal(near), far, normal(far)


def _convex_hits(o, d, pieces):
    """Entry / exit of rays through the intersection of convex pieces: (t_in, n_in, t_out, n_out), n outward."""
    hits = [piece(o, d) for piece in pieces]
    near = np.stack([h[0] for h in hits]), np.stack([h[1] for h in hits])
    far = np.stack([h[2] for h in hits]), np.stack([h[3] for h in hits])
    i_in, i_out = np.argmax(near[0], 0)[None], np.argmin(far[0], 0)[None]
    t_in = np.take_along_axis(near[0], i_in, 0)[0]
    t_out = np.take_along_axis(far[0], i_out, 0)[0]
    n_in = np.take_along_axis(near[1], i_in[..., None], 0)[0]
    n_out = np.take_along_axis(far[1], i_out[..., None], 0)[0]
    return t_in, n_in, t_out, n_out


def convex_refraction(K, width: int, height: int, R, t, pieces, ior: float, screen_depth: float):
    """Flow, valid, mask of a convex glass solid posed model-to-camera (R, t) in front of the screen plane.

    The solid is the intersection of `pieces` (functions of model-frame rays, see `_slab`, `_cylinder`): a ray
    enters through one face and leaves through one, refracted twice (total internal reflection: not valid)."""
    with np.errstate(invalid="ignore", divide="ignore"):     # rays that miss carry nan until masked
        return _convex_refraction(K, width, height, R, t, pieces, ior, screen_depth)


def _convex_refraction(K, width, height, R, t, pieces, ior, screen_depth):
    K, R = np.asarray(K, np.float64), np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    d0 = pixel_rays(K, width, height) @ R                # model frame: R^T d
    o0 = np.broadcast_to(-R.T @ t, d0.shape)
    t_in, n_in, t_out, _ = _convex_hits(o0, d0, pieces)
    mask = np.isfinite(t_in) & (t_in > 0) & (t_in < t_out)
    p1 = o0 + d0 * np.where(mask, t_in, 0.0)[..., None]
    d1, _ = refract(d0, n_in, 1.0 / ior)
    _, _, s_out, n2 = _convex_hits(p1, d1, pieces)
    p2 = p1 + d1 * np.where(mask, s_out, 0.0)[..., None]
    d2, ok = refract(d1, -n2, ior)
    flow, valid = _screen_flow(K, p2 @ R.T + t, d2 @ R.T, mask & ok, screen_depth)
    return flow, valid, mask


def box_refraction(K, width: int, height: int, R, t, size, ior: float, screen_depth: float):
    """`convex_refraction` of a box of `size` (x, y, z) centred on the model origin (a glass plate)."""
    half = np.asarray(size, np.float64) / 2.0
    pieces = [lambda o, d, a=a: _slab(o, d, a, -half[a], half[a]) for a in range(3)]
    return convex_refraction(K, width, height, R, t, pieces, ior, screen_depth)


def cylinder_refraction(K, width: int, height: int, R, t, radius: float, length: float, ior: float,
                        screen_depth: float):
    """`convex_refraction` of a cylinder about the model z axis, centred, with flat caps (sharp rims)."""
    pieces = [lambda o, d: _cylinder(o, d, radius), lambda o, d: _slab(o, d, 2, -length / 2.0, length / 2.0)]
    return convex_refraction(K, width, height, R, t, pieces, ior, screen_depth)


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
