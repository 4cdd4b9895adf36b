"""Scene kind `screen`: objects and distractors in front of the calibration screen (object poses, screen depth,
point lights, the background image's seed).

Image `im_id` of a split draws from `np.random.default_rng([split_seed, im_id])`, so a scene depends only on the
config, the split's seed and its id: shards, workers and resumed runs all see the same scenes.

Poses are OpenCV model-to-camera in mm. `uniform`: uniform random rotations. `upright`: the camera looks down at a
support plane at a random elevation; every object stands on that plane (model +z along its normal, its lowest
point on it) with a random yaw. Visibility is checked on surface samples: at least `min_visible_fraction` of them
must project inside the image and not behind the bounding sphere of a nearer object or distractor.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import DatasetConfig
from ..errors import InputError
from ..geometry import random_rotations
from .common import ModelGeom, model_geom, visible_fraction
from .records import Distractor, Instance, Light, Scene


# ------------------------------------------------------------------------------------------- rotations
def plane_up(elevation_rad: float) -> np.ndarray:
    """World up in the OpenCV camera frame for a camera pitched down by `elevation` (no roll)."""
    return np.array([0.0, -np.cos(elevation_rad), -np.sin(elevation_rad)])


def upright_rotation(up: np.ndarray, yaw: float) -> np.ndarray:
    """Model +z -> up, model x at `yaw` from the camera's (horizontal, no roll) x about it: the frame's columns."""
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(up, x)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * x + s * y, -s * x + c * y, up], axis=1)


# ------------------------------------------------------------------------------------------ visibility


# --------------------------------------------------------------------------------------------- sampler
def _ray(K, u, v) -> np.ndarray:
    return np.linalg.solve(np.asarray(K, np.float64), np.array([u, v, 1.0]))


def sample_scenes(cfg: DatasetConfig, models: dict, split_seed: int, images: list, threads: int = 0) -> list[Scene]:
    """The kinds' sampler (scenes.kinds): `sample_scene` of every image [(im_id, scratch folder)]; models: {obj_id:
    (mesh file, trimesh)}. No Blender here: `threads` is unused."""
    geoms = {i: model_geom(mesh) for i, (_, mesh) in models.items()}
    return [sample_scene(cfg, geoms, split_seed, im_id) for im_id, _ in images]


def sample_scene(cfg: DatasetConfig, geoms: dict[int, ModelGeom], split_seed: int, im_id: int) -> Scene:
    """The scene of image `im_id` of the split seeded `split_seed`. Raises InputError (naming the config) if
    none fits: the constraints, not the run, are at fault."""
    rng = np.random.default_rng([int(split_seed), int(im_id)])
    obj_ids = sorted(geoms)
    for _ in range(20):  # whole-image redraws
        scene = _try_scene(cfg, geoms, obj_ids, rng)
        if scene is not None:
            scene.im_id = int(im_id)
            return scene
    sc = cfg.scene
    raise InputError(cfg.path, f"scene: no scene of image {im_id} fits objects_per_image {list(sc.objects_per_image)}, "
                               f"distractors {list(sc.distractors)}, min_visible_fraction {sc.min_visible_fraction} "
                               f"at distance_mm {list(sc.distance_mm)} in {cfg.camera.width}x{cfg.camera.height}: "
                               "widen distance_mm or lower the others")


@dataclass
class _Layout:
    """The bodies of one image being placed, in order; `place` samples one more."""

    cfg: DatasetConfig
    geoms: dict
    rng: np.random.Generator
    up: np.ndarray | None                 # support-plane normal (upright), None for uniform rotations
    plane_c: float | None = None          # n . X = plane_c on the support plane, fixed by the first body
    placed: list = field(default_factory=list)      # (centre, radius) of every body placed so far
    instances: list = field(default_factory=list)
    distractors: list = field(default_factory=list)

    def _pose(self, d):
        """A rotation and a translation along the ray d, or None when the support plane rules the ray out."""
        sc, rng = self.cfg.scene, self.rng
        if self.up is None:
            R = random_rotations(1, rng)[0]
            return R, d * rng.uniform(*sc.distance_mm)
        R = upright_rotation(self.up, rng.uniform(0, 2 * np.pi))
        if self.plane_c is None:
            return R, d * rng.uniform(*sc.distance_mm)
        return R, None

    def place(self, radius: float, min_z: float, points):
        """Sample a pose for one body (surface `points`, None for distractors); (R, t) or None."""
        cfg, rng, K = self.cfg, self.rng, self.cfg.camera.K
        sc, cam = cfg.scene, cfg.camera
        for _ in range(sc.max_tries):
            d = _ray(K, rng.uniform(-0.5, cam.width - 0.5), rng.uniform(-0.5, cam.height - 0.5))
            R, t = self._pose(d)
            if t is None:   # centre at height -min_z above the plane, on the ray through (u, v)
                denom = float(self.up @ d)
                if abs(denom) < 1e-6:
                    continue
                s = (self.plane_c - min_z) / denom
                if not (sc.distance_mm[0] <= s <= sc.distance_mm[1]):
                    continue
                t = d * s
            if any(np.linalg.norm(t - c) < radius + r for c, r in self.placed):
                continue  # bounding spheres overlap: could interpenetrate
            if points is not None and not self._visible(K, R, t, radius, points):
                continue
            if self.up is not None and self.plane_c is None:
                self.plane_c = float(self.up @ t) + min_z
            return R, t
        return None

    def _visible(self, K, R, t, radius, points) -> bool:
        """The new body is visible enough, and the farther objects placed before stay so behind it."""
        cam = self.cfg.camera
        occ = [(c, r) for c, r in self.placed if c[2] < t[2]]
        if visible_fraction(K, cam.width, cam.height, points @ R.T + t, occ) < self.cfg.scene.min_visible_fraction:
            return False
        return _others_still_visible(self.cfg, K, self.instances, self.geoms, (t, radius))

    def add_object(self, obj_id: int) -> bool:
        g = self.geoms[obj_id]
        got = self.place(g.radius, g.min_z, g.points)
        if got is not None:
            self.placed.append((got[1], g.radius))
            self.instances.append(Instance(obj_id, got[0].tolist(), got[1].tolist()))
        return got is not None

    def add_distractor(self) -> None:
        """An opaque box or cylinder, when one fits (distractors are optional)."""
        rng = self.rng
        kind = "box" if rng.uniform() < 0.5 else "cylinder"
        size = rng.uniform(30, 90, size=3)
        if kind == "cylinder":
            size[1] = size[0]
        radius = float(np.linalg.norm(size) / 2)
        got = self.place(radius, -size[2] / 2, None)
        if got is None or not _others_still_visible(self.cfg, self.cfg.camera.K, self.instances, self.geoms,
                                                    (got[1], radius)):
            return
        self.placed.append((got[1], radius))
        self.distractors.append(Distractor(kind, size.tolist(), got[0].tolist(), got[1].tolist(),
                                           rng.uniform(0.05, 0.9, size=3).tolist()))


def _try_scene(cfg, geoms, obj_ids, rng) -> Scene | None:
    sc = cfg.scene
    n_obj = int(rng.integers(sc.objects_per_image[0], sc.objects_per_image[1] + 1))
    n_dis = int(rng.integers(sc.distractors[0], sc.distractors[1] + 1))
    up = plane_up(np.deg2rad(rng.uniform(*sc.elevation_deg))) if sc.rotation == "upright" else None
    layout = _Layout(cfg, geoms, rng, up)
    for _ in range(n_obj):
        if not layout.add_object(int(obj_ids[rng.integers(len(obj_ids))])):
            return None
    for _ in range(n_dis):
        layout.add_distractor()
    far = max(float(t[2]) + r for t, r in layout.placed)
    if sc.screen_depth_mm is not None:
        screen = float(sc.screen_depth_mm)
        if screen <= far:
            return None
    else:
        screen = far + sc.screen_offset_mm
    zc = float(np.mean([t[2] for t, _ in layout.placed]))
    return Scene(0, layout.instances, layout.distractors, screen, _lights(cfg.render, rng, zc),
                 rng.uniform(0.2, 1.0, size=3).tolist(), float(rng.uniform(*cfg.render.world_strength)),
                 int(rng.integers(2 ** 31)))


def _lights(r, rng, zc: float) -> list[Light]:
    """Random point lights around the objects' mean depth zc (mm), power scaled with the distance."""
    n_lights = int(rng.integers(r.light_count[0], r.light_count[1] + 1))
    return [Light((np.array([rng.uniform(-1, 1) * zc, rng.uniform(-1, 0.3) * zc, rng.uniform(-0.3, 0.8) * zc])
                   ).tolist(), float(rng.uniform(20, 120) * (zc / 500.0) ** 2),
                  (1.0 - rng.uniform(0, 0.25, size=3)).tolist()) for _ in range(n_lights)]


def _others_still_visible(cfg, K, instances, geoms, new_sphere) -> bool:
    c, r = new_sphere
    cam = cfg.camera
    for inst in instances:
        t = np.asarray(inst.t)
        if t[2] <= c[2]:
            continue  # the new body is behind this one
        g = geoms[inst.obj_id]
        X = g.points @ np.asarray(inst.R).T + t
        others = [(np.asarray(o.t), geoms[o.obj_id].radius) for o in instances
                  if o is not inst and o.t[2] < inst.t[2]] + [(c, r)]
        if visible_fraction(K, cam.width, cam.height, X, others) < cfg.scene.min_visible_fraction:
            return False
    return True
