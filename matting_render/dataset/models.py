"""Object models: procedural glass stand-ins (trimesh) or the user's CAD files, written in the BOP layout.

Stand-ins are chosen by the name's prefix (`bottle_1` -> bottle, variant 1); each variant's sizes are drawn
from a seed of its name, so the same name always gives the same mesh. All are closed and watertight, in mm,
with the model +z axis up (the axis of revolution). Vessels (bottle, cup, mug, bowl, vase) have real wall
thickness; profile corners are rounded so that the smooth vertex normals written to the PLY match the surface.
Every model goes through `shaded` (matting_render.render.normals) before it is written: the PLY's vertices and normals
are the renderers' shading mesh (split at creases: a CAD box, the mug's handle joint), so they read it unchanged.

Output (`write_models`): models/obj_XXXXXX.ply (mm, centred on the bbox centre, binary, vertex normals),
models/models_info.json (BOP fields) and models/objects.yaml (obj_id -> name, source, ior).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import UNITS_TO_MM, DatasetConfig
from ..errors import InputError

SECTIONS = 96           # segments around the axis of revolution
FILLET_MM = 1.2         # corner rounding of the profiles
Z_AXIS_SYMMETRY = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]


@dataclass
class Model:
    obj_id: int
    name: str
    mesh: object                  # trimesh.Trimesh, mm, centred on its bbox centre
    source: str                   # "procedural:bottle(variant 1)" or the CAD path
    ior: float | tuple            # one IOR, or render.ior's [min, max] that each instance draws from
    symmetries_continuous: list
    symmetries_discrete: list


# -------------------------------------------------------------------------------------- profile helpers
def _round_profile(pts: np.ndarray, fillet: float = FILLET_MM, iters: int = 3) -> np.ndarray:
    """Round the corners of an open (r, z) polyline (Chaikin), keeping its ends on the axis.

    Points are first inserted `fillet` from every corner, so only the corners are cut, not whole segments."""
    pts = np.asarray(pts, np.float64)
    dense = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        L = np.linalg.norm(b - a)
        d = min(fillet, L / 3)
        dense += [a + (b - a) * d / L, b - (b - a) * d / L, b]
    p = np.array(dense)
    for _ in range(iters):
        q = [p[0]]
        for a, b in zip(p[:-1], p[1:]):
            q += [0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b]
        q.append(p[-1])
        p = np.array(q)
    # the ends must stay on the axis; their neighbours must not cross it
    p[0, 0] = p[-1, 0] = 0.0
    p[:, 0] = np.maximum(p[:, 0], 0.0)
    keep = np.r_[True, np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6]
    return p[keep]


def _revolve(profile, sections: int = SECTIONS):
    import trimesh

    m = trimesh.creation.revolve(np.asarray(profile, np.float64), sections=sections)
    m.merge_vertices()
    if m.volume < 0:
        m.invert()
    return m


def _jitter(rng, value, rel=0.08):
    return float(value * (1.0 + rel * rng.uniform(-1, 1)))


# ------------------------------------------------------------------------------------------- recipes
def ball(rng):
    import trimesh
    return trimesh.creation.icosphere(subdivisions=4, radius=_jitter(rng, 32.0))


def bottle(rng):
    R, H, rn = _jitter(rng, 32), _jitter(rng, 190), _jitter(rng, 12)
    neck, shoulder, w, base = _jitter(rng, 45), _jitter(rng, 30), 2.5, 6.0
    zb = H - neck - shoulder        # top of the cylindrical body
    wi = w * 1.2                    # inner offsets so the wall stays >= w on the slope
    prof = [(0, 0), (R, 0), (R, zb), (rn, zb + shoulder), (rn, H), (rn - w, H),
            (rn - w, zb + shoulder + 1.0), (R - wi, zb + 1.0), (R - w, base), (0, base)]
    return _revolve(_round_profile(prof))


def cup(rng):
    R0, R1, H, w, base = _jitter(rng, 32), _jitter(rng, 40), _jitter(rng, 95), 3.0, 8.0
    prof = [(0, 0), (R0, 0), (R1, H), (R1 - w, H), (R0 - w + (R1 - R0) * base / H, base), (0, base)]
    return _revolve(_round_profile(prof))


def bowl(rng):
    R, H, w, base, foot = _jitter(rng, 70), _jitter(rng, 55), 3.5, 6.0, _jitter(rng, 35)
    prof = [(0, 0), (foot, 0), (R * 0.9, H * 0.6), (R, H), (R - w, H), (R * 0.9 - w, H * 0.6),
            (foot - w, base), (0, base)]
    return _revolve(_round_profile(prof, fillet=3.0))


def vase(rng):
    H, Rb, Rw, Rn, w, base = _jitter(rng, 160), _jitter(rng, 35), _jitter(rng, 50), _jitter(rng, 22), 3.0, 8.0
    zs = np.linspace(0, H, 24)
    # belly at 35 % of the height, a narrow neck, a flared lip
    r = Rb + (Rw - Rb) * np.sin(np.clip(zs / (0.7 * H), 0, 1) * np.pi) ** 1.2
    r = np.where(zs > 0.7 * H, Rn + (zs - 0.7 * H) / (0.3 * H) * 8.0, r)
    r[zs <= 0.7 * H] = np.maximum(r[zs <= 0.7 * H], Rn)
    outer = np.c_[r, zs]
    inner = np.c_[np.maximum(r - w, 1.0), zs][::-1]
    inner = inner[inner[:, 1] >= base]
    prof = np.vstack([[0, 0], outer, inner, [[inner[-1, 0], base], [0, base]]])
    return _revolve(_round_profile(prof, iters=2))


def tree(rng):
    H, Rb, trunk_r, trunk_h = _jitter(rng, 120), _jitter(rng, 45), 9.0, 18.0
    tiers = 3
    prof = [(0, 0), (trunk_r, 0), (trunk_r, trunk_h)]
    th = (H - trunk_h) / tiers
    for i in range(tiers):
        z0 = trunk_h + i * th * 0.85
        rr = Rb * (1 - 0.25 * i)
        prof += [(rr, z0), (rr * 0.35, z0 + th)]
    prof[-1] = (0.0, H)
    prof = np.array(prof, np.float64)
    return _revolve(_round_profile(prof, fillet=2.0))


def mug(rng):
    """A cylindrical mug with walls and a torus handle whose inner part is cut away at the cavity."""
    import trimesh

    R, H, w, base = _jitter(rng, 40), _jitter(rng, 95), 4.0, 8.0
    body = _revolve(_round_profile([(0, 0), (R, 0), (R, H), (R - w, H), (R - w, base), (0, base)]))
    a, rh = _jitter(rng, 24), 5.5
    handle = trimesh.creation.torus(major_radius=a, minor_radius=rh, major_sections=64, minor_sections=24)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # ring in the xz plane
    handle.apply_translation([R + 2.0, 0, H / 2])  # a D-shaped handle: the ring crosses the wall twice
    cavity = trimesh.creation.cylinder(radius=R - w / 2, height=3 * H, sections=SECTIONS)
    handle = trimesh.boolean.difference([handle, cavity], engine="manifold")
    m = trimesh.boolean.union([body, handle], engine="manifold")
    m.merge_vertices()
    return m


def heart(rng):
    """Taubin's heart surface as a level set (manifold3d), scaled to about 80 x 35 x 75 mm."""
    import trimesh
    from manifold3d import Manifold

    sx, sy, sz = _jitter(rng, 36), _jitter(rng, 28), _jitter(rng, 34)

    def f(x, y, z):
        x, y, z = x / sx, y / sy, z / sz
        v = (x * x + 2.25 * y * y + z * z - 1) ** 3 - x * x * z ** 3 - 0.1125 * y * y * z ** 3
        return -v  # positive inside

    b = [-1.3 * sx, -1.0 * sy, -1.2 * sz, 1.3 * sx, 1.0 * sy, 1.4 * sz]
    # tolerance: vertices on the surface; interpolated crossings of this cubic-flat function fold the mesh
    mf = Manifold.level_set(f, b, 1.5, 0.0, 0.05)
    mesh = mf.to_mesh()
    m = trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=True)
    if m.volume < 0:
        m.invert()
    return m


RECIPES = {"ball": ball, "bottle": bottle, "cup": cup, "mug": mug, "heart": heart, "tree": tree,
           "bowl": bowl, "vase": vase}
REVOLVED = {"ball", "bottle", "cup", "bowl", "vase", "tree"}


def recipe_of(name: str) -> str:
    return name.rsplit("_", 1)[0] if "_" in name else name


def procedural(name: str):
    """The stand-in mesh of `name` (mm, not yet centred) and whether it is a solid of revolution about +z."""
    kind = recipe_of(name)
    if kind not in RECIPES:
        raise KeyError(kind)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    return RECIPES[kind](rng), kind in REVOLVED


# ----------------------------------------------------------------------------------------- CAD / checks
def load_cad(path, units: str = "mm"):
    """A user mesh in `units` -> (trimesh in mm as the file lays it out, the file's vertex normals or None).
    Refuses meshes that are not closed (vertices welded by position for the check)."""
    import trimesh

    from ..io import read_mesh
    from ..render.normals import file_vertex_normals

    path = Path(path)
    raw = read_mesh(path)
    normals = file_vertex_normals(path, raw)
    closed = closed_surface(raw)   # a file split for its normals or UVs is closed too
    check_watertight(closed, path)
    m = trimesh.Trimesh(np.asarray(raw.vertices) * UNITS_TO_MM[units], raw.faces, process=False)
    if closed.volume < 0:
        m.invert()
        normals = None if normals is None else -normals
    return m, normals


def shaded(mesh, normals, crease_deg: float, source: str | None = None):
    """`mesh` with the shading vertices and normals of matting_render.render.normals (what the renderers will read back
    from the written PLY); `source` names the file in the warning when its normals were averaged over creases."""
    import trimesh

    from ..render.normals import replaced_warning, shading_mesh, warn_once

    s = shading_mesh(mesh.vertices, mesh.faces, normals, crease_deg)
    if s.replaced and source:
        warn_once(replaced_warning(source, s.replaced, crease_deg))
    return trimesh.Trimesh(s.vertices, s.faces, vertex_normals=s.normals, process=False)


def closed_surface(mesh):
    """The mesh with vertices merged by position only: vertices split for shading (creases, normals) or UVs do
    not open a surface that is closed."""
    import trimesh

    m = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    return m


def open_edge_count(mesh) -> int:
    """Edges with one face only (a closed surface has none)."""
    import trimesh

    return len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))


def check_watertight(mesh, path) -> None:
    if not mesh.is_watertight:
        raise InputError(path, f"mesh is not watertight ({open_edge_count(mesh)} open edges): refraction needs a "
                               "closed surface; close the holes (e.g. Blender 3D-Print toolbox, MeshLab) and retry")


def centre(mesh):
    """Translate so that the bbox centre is the origin (BOP convention)."""
    mesh = mesh.copy()
    mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2.0)
    return mesh


# ----------------------------------------------------------------------------------------- BOP output
def build_models(cfg: DatasetConfig) -> list[Model]:
    out = []
    for i, o in enumerate(cfg.objects):
        ior = o.ior if o.ior is not None else cfg.render.ior
        if o.file:
            (mesh, normals), revolved, source = load_cad(o.file, cfg.model_units), False, str(o.file)
        else:
            try:
                mesh, revolved = procedural(o.name)
            except KeyError:
                raise InputError(cfg.path, f"object '{o.name}' has no file and no stand-in recipe "
                                           f"(known: {', '.join(sorted(RECIPES))})") from None
            source = f"procedural:{recipe_of(o.name)}"
            check_watertight(mesh, f"<stand-in {o.name}>")
        continuous = o.symmetries_continuous
        if continuous is None:
            continuous = Z_AXIS_SYMMETRY if revolved else []
        mesh = centre(mesh)
        if not o.file:   # smooth by design (rounded profiles): trimesh's normals, split only at real creases
            normals = mesh.vertex_normals
        mesh = shaded(mesh, normals, cfg.render.crease_deg, source if o.file else None)
        ior = tuple(map(float, ior)) if isinstance(ior, tuple) else float(ior)   # a range: drawn per instance
        out.append(Model(i + 1, o.name, mesh, source, ior, continuous,
                         [list(map(float, s)) for s in o.symmetries_discrete]))
    return out


def diameter(points: np.ndarray) -> float:
    """Largest distance between two points (exact, over the convex hull's vertices, in chunks)."""
    import trimesh

    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    if len(p) > 4:
        p = trimesh.convex.convex_hull(p).vertices
    # a pair longer than a known one has both ends at least (known - max r) from the box centre: smooth models
    # keep thousands of hull vertices (the heart 13 000), most of them nearer
    r = np.linalg.norm(p - (p.min(0) + p.max(0)) / 2.0, axis=1)
    known = float(np.linalg.norm(p - p[r.argmax()], axis=1).max())
    p = p[r >= known - r.max() - 1e-9 * known]
    best = 0.0
    for i in range(0, len(p), 512):
        d = np.linalg.norm(p[i:i + 512, None] - p[None], axis=-1)
        best = max(best, float(d.max()))
    return best


def model_info(m: Model) -> dict:
    v = np.asarray(m.mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    diam = diameter(v)
    info = {"diameter": diam, "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}
    if m.symmetries_continuous:
        info["symmetries_continuous"] = m.symmetries_continuous
    if m.symmetries_discrete:
        info["symmetries_discrete"] = m.symmetries_discrete
    return info


def write_models(cfg: DatasetConfig, out_dir, models: list[Model] | None = None) -> list[Model]:
    """Write models/obj_XXXXXX.ply, models_info.json and objects.yaml under `out_dir` (of `models`, built from
    `cfg` when not given); return the models."""
    from .. import bop

    models = build_models(cfg) if models is None else models
    bop.write_models(out_dir, {m.obj_id: m.mesh for m in models}, {m.obj_id: model_info(m) for m in models},
                     {m.obj_id: {"name": m.name, "source": m.source,
                                 "ior": list(m.ior) if isinstance(m.ior, tuple) else m.ior} for m in models})
    return models
