"""Scene kind `tabletop` (issue 14): glass objects and distractors dropped on a table and settled by
Bullet, seen from cameras on a shell around them.

The table frame: millimetres, z up, the table top is the plane z = 0 centred at the origin. `drop_poses` places
the bodies above the table, apart (their bounding spheres do not overlap) and randomly turned; `settle` lets them
fall in Blender's rigid-body world (blender_scripts/settle.py) and returns their resting poses. Seeded: the same
bodies and seed give the same poses. `camera_on_shell` / `sample_camera`: OpenCV cameras (X_cam = R X + t)
looking at a point of interest from a distance and elevation range, rolled about the optical axis, kept when every
target point projects into the image.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..config import ASSET_FOLDERS, asset_files, check_camera_ranges
from ..errors import InputError
from ..geometry import project_posed, random_rotations
from .common import visible_fraction
from .records import AreaLight, Distractor, Instance, Scene, Tabletop, distractor_mesh


@dataclass(frozen=True)
class Body:
    """One rigid body: a mesh file (mm) and its pose in the table frame (R model -> table, t in mm)."""

    mesh_path: str
    R: tuple
    t: tuple


def drop_poses(meshes: list, rng: np.random.Generator, area_half_mm: float, drop_mm: float = 20.0,
               max_tries: int = 1000, where=None) -> list[Body]:
    """Poses above the table: centres within the square |x|, |y| <= area_half_mm with no two bounding spheres
    (about each mesh's centroid) overlapping in x, y, and every body's lowest point `drop_mm` above the table.
    `meshes`: [(mesh_path, trimesh.Trimesh)]. An area too small for the bodies is an InputError naming `where`
    (a config: then its key) or the mesh that did not fit."""
    bodies, placed = [], []
    for path, mesh in meshes:
        V = np.asarray(mesh.vertices, np.float64)
        c = V.mean(0)
        r = float(np.linalg.norm(V - c, axis=1).max())
        for _ in range(max_tries):
            xy = rng.uniform(-area_half_mm, area_half_mm, 2)
            if all(np.linalg.norm(xy - q) > r + rq for q, rq in placed):
                break
        else:
            raise InputError(where or path, ("scene.drop_area_mm: " if where else "") +
                             f"{len(meshes)} bodies do not fit apart on a {2 * area_half_mm:.0f} mm square drop area")
        R = random_rotations(1, rng)[0]
        lowest = float(((V - c) @ R.T)[:, 2].min())
        t = np.array([xy[0], xy[1], drop_mm - lowest]) - R @ c
        placed.append((xy, r))
        bodies.append(Body(str(path), tuple(map(tuple, R.tolist())), tuple(t.tolist())))
    return bodies


def settle(bodies: list[Body], table_half_mm: float, frames: int = 600, threads: int = 0,
           work_dir=None) -> tuple[list[Body], dict]:
    """Drop `bodies` onto the table; (their resting poses, {"frames", "settled", "moved_mm"})."""
    return settle_many([bodies], table_half_mm, frames, threads, work_dir)[0]


def settle_many(worlds: list[list[Body]], table_half_mm: float, frames: int = 600, threads: int = 0,
                work_dir=None) -> list[tuple[list[Body], dict]]:
    """`settle` for several independent drops in one Blender process (blender_scripts/settle.py)."""
    from ..render.jobs import run_blender_script

    job = {"worlds": [{"bodies": [{"mesh_path": b.mesh_path, "R": [list(r) for r in b.R], "t": list(b.t)}
                                  for b in bodies]} for bodies in worlds],
           "table_half_mm": float(table_half_mm), "frames": int(frames)}
    res = run_blender_script("settle.py", job, threads=threads, work_dir=work_dir)
    out = []
    for bodies, w in zip(worlds, res["worlds"], strict=True):
        rest = [Body(b.mesh_path, tuple(map(tuple, r["R"])), tuple(r["t"])) for b, r in zip(bodies, w["bodies"],
                                                                                            strict=True)]
        out.append((rest, {k: w[k] for k in ("frames", "settled", "moved_mm")}))
    return out


def posed_vertices(body: Body, mesh) -> np.ndarray:
    """The mesh's vertices in the table frame (mm)."""
    return np.asarray(mesh.vertices, np.float64) @ np.asarray(body.R).T + np.asarray(body.t)


def camera_on_shell(target, distance_mm: float, azimuth_deg: float, elevation_deg: float,
                    roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of an OpenCV camera (x right, y down, z forward; X_cam = R X + t) at `distance_mm` from `target`,
    seen from `elevation_deg` above the table plane and `azimuth_deg` about z, rolled by `roll_deg` about its
    optical axis (at roll 0 the image's up is the world's up)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])   # target -> camera
    eye = np.asarray(target, np.float64) + distance_mm * direction
    z = -direction
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:                  # straight down or up: any horizontal x
        x = np.array([np.cos(az + np.pi / 2), np.sin(az + np.pi / 2), 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return R, -R @ eye


def sample_camera(rng: np.random.Generator, K, width: int, height: int, target, points, distance_mm,
                  elevation_deg, roll_deg=(0.0, 0.0), margin_px: float = 0.0, max_tries: int = 200,
                  where: str = "camera") -> tuple[np.ndarray, np.ndarray]:
    """A camera on the shell around `target` (uniform azimuth, distance and elevation in their ranges) from which
    every point of `points` (N, 3, table frame, mm) lies in front and inside the image (margin_px from the
    border). No such camera in max_tries draws: InputError naming `where`."""
    check_camera_ranges(where, distance_mm, elevation_deg, roll_deg)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    for _ in range(max_tries):
        R, t = camera_on_shell(target, rng.uniform(*distance_mm), rng.uniform(0.0, 360.0),
                               rng.uniform(*elevation_deg), rng.uniform(*roll_deg))
        if ((P @ R.T + t)[:, 2] <= 0).any():
            continue
        uv = project_posed(K, R, t, P)
        if ((uv >= margin_px) & (uv <= np.array([width - 1, height - 1]) - margin_px)).all():
            return R, t
    raise InputError(where, f"no camera at {distance_mm[0]}-{distance_mm[1]} mm, elevation {elevation_deg[0]}-"
                            f"{elevation_deg[1]} deg keeps the objects in the {width}x{height} image "
                            f"({max_tries} draws): move the cameras back or narrow the objects' area")


# ------------------------------------------------------------------------------------------ whole scenes
DROP_TRIES = 5


@dataclass
class _Drop:
    """One image's bodies between drawing them and their camera: its generator carries on after the physics."""

    im_id: int
    rng: np.random.Generator
    chosen: list          # glass obj_ids
    distractors: list     # [(records.Distractor, its mesh file)]
    meshes: list          # [(mesh file, trimesh)], glass first
    rest: list | None = None


def sample_tabletop(cfg, models: dict, split_seed: int, im_id: int, work, threads: int = 0):
    """The tabletop scene of image `im_id` (see `sample_tabletops`)."""
    return sample_tabletops(cfg, models, split_seed, [(im_id, work)], threads)[0]


def sample_tabletops(cfg, models: dict, split_seed: int, images: list, threads: int = 0) -> list:
    """The tabletop scenes of `images` [(im_id, work folder)] (docs/SCENES.md): glass objects (objects_per_image,
    drawn from `models`) and distractors dropped and settled on the table (all images' drops in one Blender
    process), a camera on the shell around the glass objects' centre that keeps every one at least
    min_visible_fraction visible (bounding-sphere occlusion, as the screen scenes), the table's look, the sky and
    area lights. Each image has its own generator (split seed, im_id): the scenes do not depend on how images are
    batched. `models`: {obj_id: (mesh file, trimesh in mm)}. Returns records.Scene objects in camera coordinates
    with their records.Tabletop. Distractor meshes for the physics go to each image's work folder."""
    from pathlib import Path

    # each asset folder listed once for all the images: {scene key: files ([] when unset)}
    assets = {key: asset_files(getattr(cfg.scene, key), suffixes) if getattr(cfg.scene, key) else []
              for key, suffixes in ASSET_FOLDERS.items()}
    drops = [_draw_bodies(cfg, models, split_seed, im_id, Path(work), assets["distractors_dir"])
             for im_id, work in images]
    pending = drops
    for _ in range(DROP_TRIES):     # a body still rocking after 10 s (a ball on a handle): drop them again
        worlds = [drop_poses(d.meshes, d.rng, cfg.scene.drop_area_mm, where=cfg.path) for d in pending]
        results = settle_many(worlds, cfg.scene.table_half_mm, threads=threads,
                              work_dir=Path(images[0][1]) / "settle")
        for d, (rest, info) in zip(pending, results, strict=True):
            posed = [posed_vertices(b, m) for b, (_, m) in zip(rest, d.meshes, strict=True)]
            if info["settled"] and all(np.abs(v[:, :2]).max() < cfg.scene.table_half_mm for v in posed):
                d.rest = rest
        pending = [d for d in pending if d.rest is None]
        if not pending:
            break
    else:
        raise InputError(cfg.path, f"scene: image {pending[0].im_id}'s bodies did not come to rest on the table "
                                   f"in {DROP_TRIES} drops: widen table_half_mm or drop_area_mm")
    return [_place_camera(cfg, d, assets) for d in drops]


def _draw_bodies(cfg, models: dict, split_seed: int, im_id: int, work, mesh_files: list) -> _Drop:
    """The image's glass objects and distractors (their meshes written to `work`)."""
    sc = cfg.scene
    rng = np.random.default_rng([int(split_seed), int(im_id)])
    obj_ids = sorted(models)
    n_obj = int(rng.integers(sc.objects_per_image[0], sc.objects_per_image[1] + 1))
    n_dis = int(rng.integers(sc.distractors[0], sc.distractors[1] + 1))
    chosen = [int(obj_ids[rng.integers(len(obj_ids))]) for _ in range(n_obj)]
    distractors = []
    for j in range(n_dis):
        d = _draw_distractor(rng, mesh_files)
        path = work / f"distractor_{j}.ply"
        distractor_mesh(d).export(path)
        distractors.append((d, str(path)))
    meshes = [(str(models[i][0]), models[i][1]) for i in chosen] + [(p, distractor_mesh(d)) for d, p in distractors]
    return _Drop(int(im_id), rng, chosen, distractors, meshes)


def _draw_distractor(rng: np.random.Generator, mesh_files: list):
    """A box or cylinder 30-90 mm, or (given mesh files) one of them scaled to a largest extent of 40-120 mm; a
    random PBR material (colour, roughness, a third of them metallic). Its pose is set by the drop."""
    from ..io import read_mesh

    color = rng.uniform(0.05, 0.9, size=3).tolist()
    look = {"roughness": float(rng.uniform(0.1, 0.9)), "metallic": float(rng.uniform() < 1 / 3)}
    if mesh_files:
        path = mesh_files[int(rng.integers(len(mesh_files)))]
        extents = read_mesh(path).extents
        if not np.all(np.isfinite(extents)) or extents.max() <= 0:
            raise InputError(path, "scene.distractors_dir: mesh has no extent")
        scale = float(rng.uniform(40, 120) / extents.max())
        return Distractor("mesh", (extents * scale).tolist(), np.eye(3).tolist(), [0.0, 0.0, 0.0], color,
                          mesh_path=str(path), scale=scale, **look)
    kind = "box" if rng.uniform() < 0.5 else "cylinder"
    size = rng.uniform(30, 90, size=3)
    if kind == "cylinder":
        size[1] = size[0]
    return Distractor(kind, size.tolist(), np.eye(3).tolist(), [0.0, 0.0, 0.0], color, **look)


def _table_assets(sc, rng: np.random.Generator, assets: dict) -> dict:
    """records.Tabletop's optional parts: a photo on the table, walls, an environment map (drawn only when set)."""
    out = {}
    if sc.table_textures_dir:
        files = assets["table_textures_dir"]
        out.update(texture=files[int(rng.integers(len(files)))], texture_tile_mm=float(rng.uniform(200, 800)),
                   texture_rotation_deg=float(rng.uniform(0, 360)))
    if sc.walls:
        out.update(walls=True, wall_color=rng.uniform(0.2, 0.9, 3).tolist())
    if sc.hdri_dir:
        files = assets["hdri_dir"]
        out.update(hdri=files[int(rng.integers(len(files)))], hdri_rotation_deg=float(rng.uniform(0, 360)),
                   hdri_strength=float(rng.uniform(*sc.hdri_strength)))
    return out


def _place_camera(cfg, d: _Drop, assets: dict):
    """The settled image's camera, screen depth, table look and lights: its records.Scene."""
    sc, cam, rng, n_obj = cfg.scene, cfg.camera, d.rng, len(d.chosen)
    posed = [posed_vertices(b, m) for b, (_, m) in zip(d.rest, d.meshes, strict=True)]
    spheres = [(v.mean(0), float(np.linalg.norm(v - v.mean(0), axis=1).max())) for v in posed]
    glass_pts = [v[:: max(1, len(v) // 800)] for v in posed[:n_obj]]
    target = np.mean([c for c, _ in spheres[:n_obj]], axis=0)
    for _ in range(sc.max_tries):
        R, t = sample_camera(rng, cam.K, cam.width, cam.height, target, np.concatenate(glass_pts),
                             sc.distance_mm, sc.elevation_deg, sc.roll_deg, margin_px=2.0, where=str(cfg.path))
        cams = [(R @ c + t, r) for c, r in spheres]
        if all(visible_fraction(cam.K, cam.width, cam.height, p @ R.T + t,
                                [o for j, o in enumerate(cams) if j != k and o[0][2] < cams[k][0][2]])
               >= sc.min_visible_fraction for k, p in enumerate(glass_pts)):
            break
    else:
        raise InputError(cfg.path, f"scene: no camera keeps image {d.im_id}'s {n_obj} glass objects "
                                   f"{sc.min_visible_fraction} visible: lower min_visible_fraction or "
                                   "objects_per_image")

    def to_camera(b):
        return (R @ np.asarray(b.R)).tolist(), (R @ np.asarray(b.t) + t).tolist()

    instances = [Instance(i, *to_camera(b)) for i, b in zip(d.chosen, d.rest[:n_obj], strict=True)]
    dis = [dataclasses.replace(x, R=R_c, t=t_c) for (x, _), b in zip(d.distractors, d.rest[n_obj:], strict=True)
           for R_c, t_c in [to_camera(b)]]
    screen = max(float(c[2]) + r for c, r in cams[:n_obj]) + sc.screen_offset_mm
    lights = [AreaLight([float(rng.uniform(-300, 300)), float(rng.uniform(-300, 300)),
                         float(rng.uniform(500, 900))], float(rng.uniform(200, 500)), float(rng.uniform(1, 6)),
                        (1.0 - rng.uniform(0, 0.2, 3)).tolist())
              for _ in range(int(rng.integers(sc.area_lights[0], sc.area_lights[1] + 1)))]
    table = Tabletop(R=R.tolist(), t=t.tolist(), half_mm=float(sc.table_half_mm),
                     colors=[rng.uniform(0.05, 0.8, 3).tolist(), rng.uniform(0.05, 0.8, 3).tolist()],
                     roughness=float(rng.uniform(0.2, 0.9)), texture_cells_per_m=float(rng.uniform(5, 60)),
                     sun_elevation_deg=float(rng.uniform(*sc.sun_elevation_deg)),
                     sun_azimuth_deg=float(rng.uniform(0, 360)), sky_strength=float(rng.uniform(*sc.sky_strength)),
                     area_lights=lights, **_table_assets(sc, rng, assets))
    seed = int(rng.integers(2 ** 31))
    table = dataclasses.replace(table, **_surroundings(sc, rng, table))   # drawn last: earlier draws unchanged
    return Scene(int(d.im_id), instances, dis, screen, background_seed=seed, tabletop=table, kind="tabletop",
                 keeps_rgb=True)


def _surroundings(sc, rng: np.random.Generator, table) -> dict:
    """The floor and, with scene.textures bank, the looks of the table (unless a photo folder gave it one),
    walls and floor (scenes/textures.py)."""
    from .textures import bank_photos, draw_texture

    out = {"floor": bool(sc.floor)}
    if sc.textures == "bank":
        photos = bank_photos()
        if not table.texture:
            out["table_look"] = draw_texture(rng, photos)
        if table.walls:
            out["wall_look"] = draw_texture(rng, photos, scale_mm=(300.0, 1500.0))
        if sc.floor:
            out["floor_look"] = draw_texture(rng, photos, scale_mm=(300.0, 1500.0))
    return out
