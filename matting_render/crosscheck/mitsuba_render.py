"""One instance's calibration scene rebuilt in Mitsuba 3 and rendered two independent ways.

The object alone (the matte is amodal), posed model-to-camera, in front of a screen plane at camera depth
`screen_depth_mm`, perpendicular to the optical axis:
- `trace_refraction`: one ray per pixel centre through the dielectric (Snell + Fresnel, following the refracted
  branch; total internal reflection reflects, or stops), onto the screen, projected back: flow, valid, mask.
- `render_rho`: the white screen (emission 1, black world) seen through Mitsuba's `dielectric` BSDF with its
  `path` integrator at many samples per pixel-centre ray; over the object-free white (= 1) that is rho.
Inside Mitsuba everything is in metres in the OpenCV camera frame (the dataset is in mm): the mesh is posed in
numpy, so the camera sits at the origin looking down +z. See docs/CROSSCHECK.md.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from ..geometry import pixel_rays, project
from ..render.normals import CREASE_DEG, read_shading_mesh
from .mitsuba_setup import select_variant

MM = 1e-3                 # dataset mm -> Mitsuba metres
SPAWN_EPS = 1e-6          # m; new ray origins move this far along the new direction (default spawn: 0.1 px errors)


# ----------------------------------------------------------------------------------------------- posed mesh
def load_posed_mesh(mesh_path, R, t, crease_deg: float = CREASE_DEG):
    """PLY/OBJ (mm, model frame) -> trimesh in the camera frame, metres, with the shading normals Blender uses.

    Vertices, faces and normals are `normals.read_shading_mesh`'s, the arrays blender_scripts/bcommon.import_mesh
    gives Blender (split at creases of more than crease_deg), so both renderers see the same surface.
    """
    import trimesh

    mesh = read_shading_mesh(mesh_path, crease_deg)
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    verts = (mesh.vertices @ R.T + t) * MM
    return trimesh.Trimesh(verts, np.array(mesh.faces), vertex_normals=mesh.normals @ R.T, process=False)


def projected_roi(mesh_cam, K, width: int, height: int, pad: int = 2):
    """Pixel box (x0, y0, x1, y1), exclusive ends, covering the mesh's projection; whole image if it is behind."""
    v = np.asarray(mesh_cam.vertices)
    if (v[:, 2] <= 0).any():
        return 0, 0, width, height
    q = project(K, v)
    x0, y0 = np.floor(q.min(0)).astype(int) - pad
    x1, y1 = np.ceil(q.max(0)).astype(int) + pad + 1
    return max(x0, 0), max(y0, 0), min(max(x1, 0), width), min(max(y1, 0), height)


def code_area(width: int, height: int, margin_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel box (lo, hi) a Gray-code screen with this margin can decode: [-0.5 - margin, W - 0.5 + margin] x .."""
    return (np.array([-0.5 - margin_px, -0.5 - margin_px]),
            np.array([width - 0.5 + margin_px, height - 0.5 + margin_px]))


# ----------------------------------------------------------------------------------------------- scene
def load_scene(mi, mesh_cam, ior: float | None = None, screen: dict | None = None):
    """Mitsuba scene of the posed mesh (dielectric when ior is given) and optionally the emitting screen."""
    import trimesh

    with tempfile.TemporaryDirectory(prefix="mr_xc_") as tmp:
        ply = os.path.join(tmp, "mesh.ply")
        with open(ply, "wb") as f:
            f.write(trimesh.exchange.ply.export_ply(mesh_cam, vertex_normal=True, include_attributes=False))
        obj = {"type": "ply", "filename": ply, "face_normals": False}
        if ior is not None:
            obj["bsdf"] = {"type": "dielectric", "int_ior": float(ior), "ext_ior": 1.0}
        desc = {"type": "scene", "object": obj}
        if screen is not None:
            desc["screen"] = screen
        return mi.load_dict(desc)


def screen_emitter(mi, K, width, height, screen_depth_m: float, margin_px: float | None) -> dict:
    """Emitting rectangle (radiance 1, black, facing the camera) covering the code area, or a huge one."""
    K = np.asarray(K, np.float64)
    if margin_px is None:
        lo, hi = np.array([-1e4, -1e4]), np.array([1e4, 1e4])
    else:
        uv_lo, uv_hi = code_area(width, height, margin_px)
        ctr, f = K[:2, 2], np.array([K[0, 0], K[1, 1]])
        lo, hi = (uv_lo - ctr) / f * screen_depth_m, (uv_hi - ctr) / f * screen_depth_m
    c, h = (lo + hi) / 2, (hi - lo) / 2
    T = mi.ScalarTransform4f
    to_world = T().translate([c[0], c[1], screen_depth_m]) @ T().scale([h[0], h[1], 1.0]) @ T().rotate([1, 0, 0], 180)
    return {"type": "rectangle", "to_world": to_world,
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}


# ----------------------------------------------------------------------------------------------- refraction trace
def _not(x):
    """Logical not for drjit masks and for the plain bools of scalar_rgb (where ~True is -2)."""
    return (not x) if isinstance(x, bool) else ~x


def _trace_kernel(mi, dr, scene, o, d, screen_depth_m: float, ior: float, max_depth: int, tir_reflects=True):
    """Trace rays (drjit arrays, or scalars in scalar_rgb) to the screen. Returns (landing point, landed, hit).

    tir_reflects False: a ray stops (never lands) at total internal reflection."""
    first = scene.ray_intersect(mi.Ray3f(o, d))
    mask = first.is_valid()
    active = mi.Bool(mask)
    landed = mi.Bool(False)
    land = mi.Point3f(0.0)
    si = first
    for depth in range(max_depth + 1):
        if depth > 0:
            si = scene.ray_intersect(mi.Ray3f(o, d), active)
        s = (screen_depth_m - o.z) / d.z        # ray parameter of the screen plane
        hit = active & si.is_valid() & _not((s > 0) & (si.t > s))   # object hit before the screen
        out = active & _not(hit) & (depth > 0)
        land = dr.select(out & (s > 0), o + s * d, land)
        landed |= out & (s > 0)
        active = hit
        if not dr.any(active):
            break
        wi = -d
        entering = dr.dot(wi, si.n) > 0          # side from the geometric normal, as Cycles decides it
        n = dr.select(entering, si.sh_frame.n, -si.sh_frame.n)   # smooth shading normal on the incident side
        eta = dr.select(entering, ior, 1.0 / ior)
        F, cos_t, _, eta_ti = mi.fresnel(dr.maximum(dr.dot(wi, n), 1e-7), eta)
        tir = F >= 1.0
        if not tir_reflects:
            active = active & _not(tir)
        d_new = dr.normalize(dr.select(tir, mi.reflect(wi, n), mi.refract(wi, n, cos_t, eta_ti)))
        o = dr.select(active, si.p + SPAWN_EPS * d_new, o)
        d = dr.select(active, d_new, d)
        if hasattr(dr, "eval") and not isinstance(o.x, float):
            dr.eval(o, d, active, land, landed)
    return land, landed, mask


def _to_np(x, n: int) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(-1, n) if n > 1 else np.asarray(x).reshape(-1)


def _vec3(cls, a: np.ndarray):
    a = np.asarray(a, np.float32)
    return cls(a[:, 0], a[:, 1], a[:, 2])


def _trace_camera_rays(scene, variant: str, dirs: np.ndarray, screen_depth_m: float, ior: float, max_depth: int,
                       tir_reflects: bool):
    """Rays from the camera centre along `dirs` (n, 3) traced to the screen, one by one in scalar_rgb, else all
    at once: landing points (n, 3) float64 m, landed (n,) bool, hit the object (n,) bool."""
    import drjit as dr
    import mitsuba as mi

    if variant.startswith("scalar"):
        out = [_trace_kernel(mi, dr, scene, mi.Point3f(0.0), mi.Vector3f(*map(float, dv)), screen_depth_m, ior,
                             max_depth, tir_reflects) for dv in dirs]
        land = np.array([[p.x, p.y, p.z] for p, _, _ in out], np.float64)
        landed = np.array([bool(ok) for _, ok, _ in out])
        hit = np.array([bool(m) for _, _, m in out])
        return land, landed, hit
    zeros = np.zeros_like(dirs)
    p, ok, m = _trace_kernel(mi, dr, scene, _vec3(mi.Point3f, zeros), _vec3(mi.Vector3f, dirs), screen_depth_m,
                             ior, max_depth, tir_reflects)
    land = np.stack([_to_np(p.x, 1), _to_np(p.y, 1), _to_np(p.z, 1)], -1).astype(np.float64)
    return land, np.asarray(ok, bool).reshape(-1), np.asarray(m, bool).reshape(-1)


def _flow_from_landings(land, landed, hit, K, roi, width: int, height: int, margin_px: float | None):
    """Flow q - p (n, 2) of the box's pixels (row-major) from their screen landings, 0 where invalid, and valid.

    Valid = hit, landed, finite, and (with margin_px) the landing projects into the code area."""
    x0, y0, x1, y1 = roi
    with np.errstate(divide="ignore", invalid="ignore"):
        q = project(K, land)
    u, v = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    f = q - np.stack([u.ravel(), v.ravel()], -1)
    ok = landed & hit & np.isfinite(f).all(-1)
    if margin_px is not None:
        lo, hi = code_area(width, height, margin_px)
        ok &= (q[:, 0] >= lo[0]) & (q[:, 0] <= hi[0])
        ok &= (q[:, 1] >= lo[1]) & (q[:, 1] <= hi[1])
    return np.where(ok[:, None], f, 0.0), ok


def trace_refraction(mesh_path, R, t, K, width: int, height: int, screen_depth_mm: float, ior: float,
                     max_depth: int = 16, margin_px: float | None = None, variant: str = "auto",
                     tir_reflects: bool = True, crease_deg: float = CREASE_DEG):
    """Mitsuba refraction-only trace of one instance: flow (H, W, 2) px float32, valid (H, W) bool, mask bool.

    R, t: model-to-camera pose (OpenCV, t in mm). margin_px: when given, landings outside the code area
    [-0.5 - margin, W - 0.5 + margin] are invalid (what the Gray-code screen can decode); None: no limit.
    tir_reflects False: total internal reflection ends the ray (invalid) instead of reflecting it.
    crease_deg: the shading normals' crease angle (`load_posed_mesh`), as the matte was rendered with.
    Only the pixels of the mesh's projected box are traced; the others miss.
    """
    import mitsuba as mi

    variant = select_variant(variant)
    K = np.asarray(K, np.float64).reshape(3, 3)
    mesh = load_posed_mesh(mesh_path, R, t, crease_deg)
    scene = load_scene(mi, mesh)
    x0, y0, x1, y1 = roi = projected_roi(mesh, K, width, height)
    flow = np.zeros((height, width, 2), np.float32)
    valid = np.zeros((height, width), bool)
    mask = np.zeros((height, width), bool)
    if x1 <= x0 or y1 <= y0:
        return flow, valid, mask
    dirs = pixel_rays(K, width, height)[y0:y1, x0:x1].reshape(-1, 3)
    land, landed, hit = _trace_camera_rays(scene, variant, dirs, float(screen_depth_mm) * MM, ior, max_depth,
                                           tir_reflects)
    f, ok = _flow_from_landings(land, landed, hit, K, roi, width, height, margin_px)
    h, w = y1 - y0, x1 - x0
    flow[y0:y1, x0:x1] = f.reshape(h, w, 2)
    valid[y0:y1, x0:x1] = ok.reshape(h, w)
    mask[y0:y1, x0:x1] = hit.reshape(h, w)
    return flow, valid, mask


# ----------------------------------------------------------------------------------------------- rho
def _radiance_sums_scalar(mi, scene, integrator, dirs: np.ndarray, spp: int, seed: int) -> np.ndarray:
    """Sum over `spp` paths of the radiance along each camera ray `dirs` (n, 3), ray by ray (scalar_rgb)."""
    acc = np.zeros(len(dirs), np.float64)
    sampler = mi.load_dict({"type": "independent"})
    for s in range(spp):
        sampler.seed(seed * 7919 + s, 1)
        for i, dv in enumerate(dirs):
            val, _, _ = integrator.sample(scene, sampler, mi.Ray3f(mi.Point3f(0.0), mi.Vector3f(*map(float, dv))))
            acc[i] += val[0]
    return acc


def _radiance_sums_vector(mi, scene, integrator, dirs: np.ndarray, spp: int, seed: int,
                          chunk_lanes: int) -> np.ndarray:
    """Sum over `spp` paths of the radiance along each camera ray `dirs` (n, 3), in passes of at most
    `chunk_lanes` paths (llvm_ad_rgb)."""
    n_rays = len(dirs)
    acc = np.zeros(n_rays, np.float64)
    sampler = mi.load_dict({"type": "independent"})
    per = max(1, min(spp, chunk_lanes // n_rays))   # samples per pass, bounding memory
    done, k = 0, 0
    while done < spp:
        n = min(per, spp - done)
        d = np.repeat(dirs, n, axis=0)
        sampler.seed(seed * 7919 + k, d.shape[0])
        ray = mi.Ray3f(_vec3(mi.Point3f, np.zeros_like(d)), _vec3(mi.Vector3f, d))
        val, _, _ = integrator.sample(scene, sampler, ray)
        acc += np.asarray(val.x, np.float64).reshape(n_rays, n).sum(1)
        done, k = done + n, k + 1
    return acc


def render_rho(mesh_path, R, t, K, width: int, height: int, screen_depth_mm: float, ior: float,
               spp: int = 1024, pixels: np.ndarray | None = None, margin_px: float | None = None,
               max_depth: int = 32, seed: int = 0, variant: str = "auto", chunk_lanes: int = 1 << 21,
               crease_deg: float = CREASE_DEG):
    """rho (H, W) float32: the white screen seen through Mitsuba's dielectric (int_ior = ior, ext_ior 1), black world.

    Each pixel is `spp` paths along its pixel-centre ray (path integrator, no Russian roulette), divided by the
    object-free white, which is the emission 1. pixels: bool (H, W) of the pixels to render (default: the box
    of the projected mesh); the others are 1, the object-free value. margin_px: screen size as the code area.
    crease_deg: as `trace_refraction`'s.
    """
    import mitsuba as mi

    variant = select_variant(variant)
    K = np.asarray(K, np.float64).reshape(3, 3)
    mesh = load_posed_mesh(mesh_path, R, t, crease_deg)
    zs = float(screen_depth_mm) * MM
    scene = load_scene(mi, mesh, ior=ior, screen=screen_emitter(mi, K, width, height, zs, margin_px))
    integrator = mi.load_dict({"type": "path", "max_depth": int(max_depth), "rr_depth": int(max_depth) + 1,
                               "hide_emitters": False})
    rho = np.ones((height, width), np.float32)
    if pixels is None:
        x0, y0, x1, y1 = projected_roi(mesh, K, width, height)
        pixels = np.zeros((height, width), bool)
        pixels[y0:y1, x0:x1] = True
    idx = np.flatnonzero(np.asarray(pixels, bool))
    if idx.size == 0:
        return rho
    dirs = pixel_rays(K, width, height).reshape(-1, 3)[idx]
    if variant.startswith("scalar"):
        acc = _radiance_sums_scalar(mi, scene, integrator, dirs, spp, seed)
    else:
        acc = _radiance_sums_vector(mi, scene, integrator, dirs, spp, seed, chunk_lanes)
    rho.reshape(-1)[idx] = (acc / spp).astype(np.float32)
    return rho
