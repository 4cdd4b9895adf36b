"""A tiny synthetic BOP dataset with mattes, for tests only.

THIS IS A FIXTURE, NOT A RENDERER. Geometry is exact: an asymmetric convex glass-like mesh, poses in front of a
pinhole camera, and mask / mask_visib / xyz / depth by trimesh ray casting (first hit). The matte is only
plausible: flow is a smooth field of the camera-frame surface normal (a thin-lens-like bend, in full-image pixels),
rho falls off with the viewing angle, valid = mask. The RGB image is that matte composited over a procedural
background with the TOM-Net equation, so the network sees pose-dependent distortions as in real renders.
Everything is written through matting_render.io in the layout of ../shared/CONVENTIONS.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matting_render import io

# an asymmetric convex "wedge" (mm): no rotation maps it onto itself
WEDGE_POINTS = np.array([
    [-30, -18, -10], [32, -20, -12], [-28, 22, -9], [25, 18, -14], [-20, -15, 14], [18, -10, 18],
    [-12, 16, 8], [6, 4, 24], [34, 0, -2], [-33, 3, 2],
], np.float64)


def make_mesh(scale: float = 1.0):
    import trimesh

    mesh = trimesh.convex.convex_hull(WEDGE_POINTS * scale)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)  # BOP: centred on the bounding-box centre
    return mesh


def models_info_entry(mesh) -> dict:
    v = np.asarray(mesh.vertices)
    diam = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    lo, hi = mesh.bounds
    return {"diameter": diam, "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}


def render_instance(mesh, R, t, K, w, h):
    """Ray-cast one posed mesh: (mask HxW bool, xyz HxWx3 model mm, depth HxW mm, camera normals HxWx3)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    dirs = rays @ R  # = (R^T d) per row: camera ray into the model frame
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(-R.T @ t, dirs.shape)
    loc, idx_ray, idx_tri = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    mask = np.zeros(h * w, bool)
    xyz = np.zeros((h * w, 3))
    nrm = np.zeros((h * w, 3))
    mask[idx_ray] = True
    xyz[idx_ray] = loc
    nrm[idx_ray] = mesh.face_normals[idx_tri] @ R.T
    depth = np.where(mask, (xyz @ R.T + t)[:, 2], 0.0)
    return mask.reshape(h, w), xyz.reshape(h, w, 3), depth.reshape(h, w), nrm.reshape(h, w, 3)


def _bbox(mask):
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def write_fixture(root, n_images: int = 8, width: int = 128, height: int = 96, seed: int = 0,
                  split: str = "train_pbr", n_objects: int = 1) -> Path:
    """Write DATASET root with `n_images` views (one instance each, objects cycling) and return its path."""
    from matting_render.backgrounds import linear_to_srgb, procedural_background_srgb, srgb_to_linear
    from matting_render.geometry import random_rotations
    from matting_render.tools.composite import composite

    root = Path(root)
    rng = np.random.default_rng(seed)
    K = np.array([[220.0, 0, (width - 1) / 2], [0, 220.0, (height - 1) / 2], [0, 0, 1]])
    meshes = {oid: make_mesh(1.0 + 0.15 * (oid - 1)) for oid in range(1, n_objects + 1)}
    for oid, mesh in meshes.items():
        with io.atomic_target(root / "models" / f"obj_{oid:06d}.ply") as tmp:
            mesh.export(tmp)
    io.write_json(root / "models" / "models_info.json", {str(o): models_info_entry(m) for o, m in meshes.items()})
    (root / "models" / "objects.yaml").write_text(
        "".join(f"{o}: {{name: wedge_{o - 1}, source: fixture, ior: 1.5}}\n" for o in meshes))
    io.write_json(root / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
                                         "width": width, "height": height, "depth_scale": 0.1})
    scene = root / split / "000000"
    gt, cam, info = {}, {}, {}
    Rs = random_rotations(n_images, rng)
    for im in range(n_images):
        oid = im % n_objects + 1
        t = np.array([rng.uniform(-25, 25), rng.uniform(-18, 18), rng.uniform(360, 440)])
        mask, xyz, depth, nrm = render_instance(meshes[oid], Rs[im], t, K, width, height)
        flow = np.where(mask[..., None], -7.0 * nrm[..., :2] + 1.5 * np.sin(xyz[..., :2] / 9.0), 0.0)
        rho = np.where(mask, 0.55 + 0.35 * np.abs(nrm[..., 2]), 1.0)
        bg = srgb_to_linear(procedural_background_srgb(width, height, rng))
        rgb = np.round(linear_to_srgb(composite(bg, flow, rho, mask)) * 255).astype(np.uint8)
        stem = f"{im:06d}_000000"
        io.write_png(scene / "rgb" / f"{im:06d}.png", rgb)
        io.write_png(scene / "depth" / f"{im:06d}.png", np.round(depth / 0.1).astype(np.uint16))
        for sub in ("mask", "mask_visib"):
            io.write_png(scene / sub / f"{stem}.png", (mask * 255).astype(np.uint8))
        io.write_flow_exr(scene / "flow" / f"{stem}.exr", flow, mask)
        io.write_gray_exr(scene / "rho" / f"{stem}.exr", rho)
        io.write_rgb_exr(scene / "xyz" / f"{stem}.exr", xyz)
        gt[str(im)] = [{"cam_R_m2c": Rs[im].reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": oid}]
        cam[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}
        bb, n = _bbox(mask), int(mask.sum())
        info[str(im)] = [{"bbox_obj": bb, "bbox_visib": bb, "px_count_all": n, "px_count_valid": n,
                          "px_count_visib": n, "visib_fract": 1.0 if n else 0.0}]
    io.write_json(scene / "scene_gt.json", gt)
    io.write_json(scene / "scene_camera.json", cam)
    io.write_json(scene / "scene_gt_info.json", info)
    if split == "test":  # BOP: which (image, object) pairs a method is scored on
        io.write_json(root / "test_targets_bop19.json",
                      [{"scene_id": 0, "im_id": int(k), "obj_id": v[0]["obj_id"], "inst_count": 1}
                       for k, v in gt.items()])
    return root
