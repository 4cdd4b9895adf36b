"""Shading normals: the one surface Blender and Mitsuba both refract through (numpy only).

`shading_mesh(V, F, vertex_normals=None, crease_deg=30)` -> `ShadingMesh` with split vertices and one unit normal
per vertex, smooth within surfaces and sharp across creases, as Blender's smooth-by-angle:
- Without normals: around each vertex the faces are grouped across the edges whose dihedral angle is at most
  `crease_deg` (edges are found by position, so vertices a file splits only for UV seams still smooth); each group
  becomes one vertex with the corner-angle weighted mean of its face normals (Blender's and trimesh's weights).
- With normals: they are kept, except at vertices where they are averaged over a crease: the faces around the
  vertex fall into two or more such groups and the normal is more than `crease_deg` from some group's normal
  (a box exported with 8 shared corners). Those vertices are split and get their groups' normals instead.
`read_shading_mesh(path, crease_deg)` does this for a mesh file (its own normals when it has them) and warns once
per file on stderr when it replaced normals. See docs/RENDERING.md, "Shading normals".
"""
from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CREASE_DEG = 30.0   # Blender's smooth-by-angle default


@dataclass(frozen=True)
class ShadingMesh:
    vertices: np.ndarray   # (n, 3) float64, the input's units; split vertices repeat positions
    faces: np.ndarray      # (m, 3) int64, the input's faces and winding
    normals: np.ndarray    # (n, 3) float64 unit shading normals
    replaced: int = 0      # vertices of the input whose given normals were averaged over a crease


def face_geometry(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (0 for degenerate faces) and corner angles (m, 3) in radians."""
    p = V[F]
    n = _unit(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    e1 = np.roll(p, -1, axis=1) - p          # corner k: to the next and to the previous vertex
    e2 = np.roll(p, 1, axis=1) - p
    l12 = np.linalg.norm(e1, axis=2) * np.linalg.norm(e2, axis=2)
    cos = np.divide(np.sum(e1 * e2, axis=2), l12, out=np.ones_like(l12), where=l12 > 0)
    return n, np.arccos(np.clip(cos, -1.0, 1.0))


def weld_by_position(V: np.ndarray) -> np.ndarray:
    """Index of each vertex's position among the distinct positions in sorted order: np.unique(V, axis=0,
    return_inverse=True)[1], by a lexicographic sort (np.unique on rows sorts structured records, 10x slower)."""
    V = np.asarray(V)
    if len(V) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort(V.T[::-1])
    s = V[order]
    new = np.r_[True, np.any(s[1:] != s[:-1], axis=1)]
    weld = np.empty(len(V), np.int64)
    weld[order] = np.cumsum(new) - 1
    return weld


def _smooth_joins(V, F, fn, crease_deg: float, same_vertex: bool) -> np.ndarray:
    """Pairs of corners (flat indices into F) that share a vertex across an edge of at most `crease_deg`.

    Edges are matched by vertex position; an edge of more or fewer than two faces is sharp. same_vertex: join
    only corners of the same input vertex (a file's own splits stay split)."""
    w = weld_by_position(V)[F]
    m = len(F)
    start = np.arange(3 * m)                                     # half-edge c runs from corner c ...
    end = (start // 3) * 3 + (start + 1) % 3                     # ... to the next corner of its face
    lo, hi = np.minimum(w.ravel()[start], w.ravel()[end]), np.maximum(w.ravel()[start], w.ravel()[end])
    # one int64 per edge, ordered as the (lo, hi) rows: np.unique(axis=0) of the rows is 10x slower
    _, edge, count = np.unique(lo.astype(np.int64) * (int(w.max()) + 1) + hi, return_inverse=True,
                               return_counts=True)
    order = np.argsort(edge, kind="stable")
    h1, h2 = order[:-1], order[1:]
    pair = (edge[h1] == edge[h2]) & (count[edge[h1]] == 2)
    h1, h2 = h1[pair], h2[pair]
    f1, f2 = h1 // 3, h2 // 3
    # a degenerate face (normal 0) joins nothing: a sliver along a crease must not smooth across it
    smooth = np.sum(fn[f1] * fn[f2], axis=1) >= np.cos(np.radians(crease_deg))
    h1, h2 = h1[smooth], h2[smooth]
    flip = w.ravel()[start[h1]] != w.ravel()[start[h2]]          # opposite directions: consistent winding
    a = np.r_[start[h1], end[h1]]
    b = np.r_[np.where(flip, end[h2], start[h2]), np.where(flip, start[h2], end[h2])]
    if same_vertex:
        keep = F.ravel()[a] == F.ravel()[b]
        a, b = a[keep], b[keep]
    return np.c_[a, b]


def _components(n: int, pairs: np.ndarray) -> np.ndarray:
    """Label of each of n nodes: the smallest node index of its connected component."""
    label = np.arange(n)
    if len(pairs) == 0:
        return label
    a, b = pairs[:, 0], pairs[:, 1]
    while True:
        low = np.minimum(label[a], label[b])
        new = label.copy()
        np.minimum.at(new, a, low)
        np.minimum.at(new, b, low)
        new = new[new]                       # pointer jumping: label[x] <= x, so a root's label is its own
        if np.array_equal(new, label):
            return label
        label = new


def _group_normals(F, label: np.ndarray, fn: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Corner-angle weighted mean face normal of each corner's group, unit length (per corner); a group of
    degenerate faces only (never hit: no area) takes its vertex's mean over all its faces."""
    weighted = np.repeat(fn, 3, axis=0) * angles.reshape(-1, 1)
    acc = np.zeros((len(label), 3))
    np.add.at(acc, label, weighted)
    per_vertex = np.zeros((F.max(initial=-1) + 1, 3))
    np.add.at(per_vertex, F.ravel(), weighted)
    g = acc[label]
    return _unit(np.where(g.any(1)[:, None], g, per_vertex[F.ravel()]))


def _averaged_over_crease(F, normals, group_n, label, crease_deg: float) -> np.ndarray:
    """Per input vertex: its given normal is unusable (not finite, zero) or averaged over a crease (its corners
    fall into two or more groups and it is more than crease_deg from one of their normals)."""
    nv = len(normals)
    v = F.ravel()
    bad = ~np.isfinite(normals).all(1) | ~normals.any(1)
    far = np.sum(normals[v] * group_n, axis=1) < np.cos(np.radians(crease_deg))
    first = np.full(nv, len(v))
    np.minimum.at(first, v, label)
    split = np.zeros(nv, bool)
    np.logical_or.at(split, v, label != first[v])                # a second group at this vertex
    far_any = np.zeros(nv, bool)
    np.logical_or.at(far_any, v, far)
    return bad | (split & far_any)


def shading_mesh(vertices, faces, vertex_normals=None, crease_deg: float = CREASE_DEG) -> ShadingMesh:
    """Split vertices and shading normals of a triangle mesh (module docstring). Vertex order is kept: every
    split copy of a vertex follows it in order of its corners; unreferenced vertices are dropped."""
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    fn, angles = face_geometry(V, F)
    given = vertex_normals is not None
    label = _components(F.size, _smooth_joins(V, F, fn, crease_deg, same_vertex=given))
    group_n = _group_normals(F, label, fn, angles)
    if not given:
        return _assemble(V, F, label, group_n, 0)
    N = np.asarray(vertex_normals, np.float64).reshape(-1, 3)
    off = np.abs(np.linalg.norm(N, axis=1) - 1.0) > 1e-6        # unit ones stay bit for bit as given
    N = np.where(off[:, None], _unit(N), N)
    redo = _averaged_over_crease(F, N, group_n, label, crease_deg)
    used = np.unique(F)
    if not redo.any() and len(used) == len(V):
        return ShadingMesh(V, F, N, 0)          # the file's normals, untouched
    # kept vertices: one group per input vertex (its first corner's label), carrying the given normal
    v = F.ravel()
    first = np.full(len(V), F.size)
    np.minimum.at(first, v, np.arange(F.size))
    keep = ~redo[v]
    label = np.where(keep, first[v], label)
    group_n = np.where(keep[:, None], N[v], group_n)
    return _assemble(V, F, label, group_n, int(redo[used].sum()))


def _unit(n: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _assemble(V, F, label, corner_n, replaced: int) -> ShadingMesh:
    """One output vertex per corner group, ordered by (input vertex, group)."""
    v = F.ravel()
    groups, first, inverse = np.unique(label, return_index=True, return_inverse=True)
    order = np.lexsort((groups, v[groups]))          # by the input vertex of the group's first corner
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new_faces = rank[inverse.reshape(-1)].reshape(F.shape)
    pick = first[order]
    return ShadingMesh(V[v[pick]], new_faces, corner_n[pick], replaced)


# ----------------------------------------------------------------------------------------------- mesh files
def file_vertex_normals(path, mesh) -> np.ndarray | None:
    """The vertex normals a PLY (nx, ny, nz) or OBJ (vn) file stores, in the order of `mesh` (the file read by
    io.read_mesh); None when it has none. trimesh reads them but does not keep them on the mesh."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        v = (mesh.metadata.get("_ply_raw") or {}).get("vertex") or {}
        data = v.get("data")
        names = getattr(getattr(data, "dtype", None), "names", None) or ()
        if {"nx", "ny", "nz"} <= set(names) and len(data) == len(mesh.vertices):
            return np.c_[data["nx"], data["ny"], data["nz"]].astype(np.float64)
    elif suffix == ".obj":
        from trimesh.exchange.obj import load_obj

        with open(path, "rb") as f:
            parts = list(load_obj(f).get("geometry", {}).values())
        if parts and all(p.get("vertex_normals") is not None for p in parts):
            V = np.concatenate([np.asarray(p["vertices"], np.float64) for p in parts])
            if V.shape == mesh.vertices.shape and np.array_equal(V, mesh.vertices):
                return np.concatenate([np.asarray(p["vertex_normals"], np.float64) for p in parts])
    return None


def replaced_warning(path, replaced: int, crease_deg: float) -> str:
    return (f"warning: {path}: {replaced} vertex normals are averaged over creases (more than {crease_deg:g} deg "
            "from a surface they touch); those vertices are split and shaded per surface (render.crease_deg)")


_WARNED: list[str] = []     # every warning of this process, once (bcommon returns them from Blender)


def warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.append(message)
        print(message, file=sys.stderr, flush=True)


def emitted_warnings() -> list[str]:
    return list(_WARNED)


def read_shading_mesh(path, crease_deg: float = CREASE_DEG) -> ShadingMesh:
    """`shading_mesh` of a mesh file (its units), with the file's own vertex normals when it has them; warns once
    on stderr when some were averaged over creases. Cached per file version: every view of a mesh reads it once."""
    p = Path(path)
    st = p.stat() if p.is_file() else None
    return _read_cached(str(p), st and (st.st_mtime_ns, st.st_size), float(crease_deg))


@functools.lru_cache(maxsize=64)
def _read_cached(path: str, _version, crease_deg: float) -> ShadingMesh:
    from ..io import read_mesh

    mesh = read_mesh(path)
    s = shading_mesh(mesh.vertices, mesh.faces, file_vertex_normals(path, mesh), crease_deg)
    if s.replaced:
        warn_once(replaced_warning(path, s.replaced, crease_deg))
    for a in (s.vertices, s.faces, s.normals):
        a.setflags(write=False)       # shared by every caller of the cache
    return s
