"""Fast CPU depth renderer (vectorised numpy z-buffer) of a triangle mesh at a pose, for VSD and tests.

Conventions (../shared/CONVENTIONS.md, docs/FORMATS.md): OpenCV camera, pose model-to-camera `x = R X + t` in mm,
pixel (u, v) = (column, row) with the centre of the top-left pixel at (0, 0) exactly as `K @ x` gives it. A pixel
is covered when its centre lies inside (or on the edge of) a projected triangle; its value is the z-depth (along
the optical axis, mm, not the ray length) of the nearest surface there, 0 where nothing is hit.

Depth is interpolated perspective-correctly (1/z is affine in the image), so a planar face renders exactly.
Triangles with a vertex at or behind `near` are dropped, not clipped: objects for VSD lie in front of the camera.
"""
from __future__ import annotations

import numpy as np

# Candidate (triangle, pixel) pairs per vectorised batch: bounds memory to ~200 MB whatever the mesh.
_BATCH = 2_000_000


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, faces (m, 3) int64) from a trimesh.Trimesh, a (vertices, faces) pair or a dict."""
    if isinstance(mesh, dict):
        v, f = mesh["pts"] if "pts" in mesh else mesh["vertices"], mesh["faces"]
    elif isinstance(mesh, (tuple, list)):
        v, f = mesh
    else:
        v, f = mesh.vertices, mesh.faces
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    return v, f


def render_depth(mesh, R, t, K, width: int, height: int, near: float = 1e-3) -> np.ndarray:
    """Depth image (height, width) float64 in mm of `mesh` (mm) at pose (R, t) seen through K; 0 where empty."""
    verts, faces = mesh_arrays(mesh)
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    K = np.asarray(K, np.float64).reshape(3, 3)
    zbuf = np.full(height * width, np.inf)

    cam = verts @ R.T + t
    tri = cam[faces]                                   # (m, 3 vertices, 3 coords)
    tri = tri[(tri[..., 2] > near).all(axis=1)]
    if len(tri):
        p = tri @ K.T
        u, v = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]   # (m, 3)
        iz = 1.0 / tri[..., 2]
        _rasterise(u, v, iz, width, height, zbuf)
    depth = zbuf.reshape(height, width)
    depth[np.isinf(depth)] = 0.0
    return depth


def _rasterise(u, v, iz, width, height, zbuf) -> None:
    """Z-buffer every projected triangle (rows of u, v, 1/z) into the flat buffer zbuf (min depth wins)."""
    x0 = np.maximum(np.ceil(u.min(1)), 0).astype(np.int64)
    x1 = np.minimum(np.floor(u.max(1)), width - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(v.min(1)), 0).astype(np.int64)
    y1 = np.minimum(np.floor(v.max(1)), height - 1).astype(np.int64)
    area = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    keep = (x0 <= x1) & (y0 <= y1) & (np.abs(area) > 1e-12)
    u, v, iz, area, x0, x1, y0 = u[keep], v[keep], iz[keep], area[keep], x0[keep], x1[keep], y0[keep]
    y1 = y1[keep]
    bw = x1 - x0 + 1
    count = bw * (y1 - y0 + 1)
    ends = np.cumsum(count)
    start = 0
    while start < len(count):
        # Faces [start, stop) whose candidate pixels fit one batch (at least one face).
        base = ends[start] - count[start]
        stop = max(start + 1, int(np.searchsorted(ends, base + _BATCH, side="right")))
        idx = np.repeat(np.arange(start, stop), count[start:stop])
        k = np.arange(ends[stop - 1] - base) - (ends[idx] - count[idx] - base)
        px = (x0[idx] + k % bw[idx]).astype(np.float64)
        py = (y0[idx] + k // bw[idx]).astype(np.float64)
        ui, vi = u[idx], v[idx]
        # Barycentrics at the pixel centre (signed areas over the face area: winding-independent).
        w0 = ((ui[:, 1] - px) * (vi[:, 2] - py) - (ui[:, 2] - px) * (vi[:, 1] - py)) / area[idx]
        w1 = ((ui[:, 2] - px) * (vi[:, 0] - py) - (ui[:, 0] - px) * (vi[:, 2] - py)) / area[idx]
        w2 = 1.0 - w0 - w1
        eps = -1e-10
        inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
        izi = iz[idx]
        invz = w0 * izi[:, 0] + w1 * izi[:, 1] + w2 * izi[:, 2]
        inside &= invz > 0
        flat = py[inside].astype(np.int64) * width + px[inside].astype(np.int64)
        np.minimum.at(zbuf, flat, 1.0 / invz[inside])
        start = stop


class DepthRenderer:
    """Depth renders of several models, by object id, with the toolkit's `render_object` shape of call.

    `models` maps obj_id -> mesh (trimesh / (vertices, faces)); `width`, `height` fix the image size.
    """

    def __init__(self, models: dict, width: int, height: int):
        self.models = {int(k): mesh_arrays(m) for k, m in models.items()}
        self.width, self.height = int(width), int(height)

    def render(self, obj_id: int, R, t, K) -> np.ndarray:
        return render_depth(self.models[int(obj_id)], R, t, K, self.width, self.height)
