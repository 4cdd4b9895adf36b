"""Scene sampler: deterministic, poses inside the view and the distance range, upright objects share a plane."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from matting_render.config import load_config
from matting_render.dataset import models
from matting_render.geometry import project
from matting_render.scenes.common import model_geom, visible_fraction
from matting_render.scenes.screen import sample_scene

CONFIGS = Path(__file__).resolve().parent.parent / "configs" / "datasets"


@pytest.fixture(scope="module")
def demo():
    cfg = load_config(CONFIGS / "demo.yaml")
    geoms = {m.obj_id: model_geom(m.mesh) for m in models.build_models(cfg)}
    return cfg, geoms


def test_deterministic_and_split_seeds_differ(demo):
    cfg, geoms = demo
    a = [sample_scene(cfg, geoms, 1, i).to_dict() for i in range(5)]
    b = [sample_scene(cfg, geoms, 1, i).to_dict() for i in range(5)]
    c = [sample_scene(cfg, geoms, 2, i).to_dict() for i in range(5)]
    assert a == b
    assert all(x["instances"][0]["t"] != y["instances"][0]["t"] for x, y in zip(a, c))


def test_upright_on_one_plane_inside_view(demo):
    cfg, geoms = demo
    cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, objects_per_image=(3, 3),
                                                             min_visible_fraction=0.8, distance_mm=(400, 900)))
    K = np.array(cfg.camera.K)
    for i in range(10):
        s = sample_scene(cfg, geoms, 7, i)
        ups = [np.asarray(inst.R)[:, 2] for inst in s.instances]
        assert len(s.instances) == 3
        for u in ups:
            assert np.allclose(u, ups[0]) and np.isclose(u[0], 0) and u[1] < 0  # up points up in the image
        # every object's lowest point lies on the same support plane
        heights = [ups[0] @ np.asarray(inst.t) + geoms[inst.obj_id].min_z for inst in s.instances]
        assert np.allclose(heights, heights[0])
        for inst in s.instances:
            R, t = np.asarray(inst.R), np.asarray(inst.t)
            assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
            assert 400 <= t[2] <= 900
            X = geoms[inst.obj_id].points @ R.T + t
            uv = project(K, X)
            inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= 159.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= 119.5)
            assert inside.mean() >= 0.8
        # no two bounding spheres overlap; the screen is behind all of them
        for a in s.instances:
            for b in s.instances:
                if a is not b:
                    d = np.linalg.norm(np.subtract(a.t, b.t))
                    assert d >= geoms[a.obj_id].radius + geoms[b.obj_id].radius
            assert s.screen_depth > a.t[2] + geoms[a.obj_id].radius


def test_uniform_rotations_cover_so3(demo):
    cfg, geoms = demo
    cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, rotation="uniform", distractors=(1, 1)))
    zs = np.array([np.asarray(sample_scene(cfg, geoms, 3, i).instances[0].R)[:, 2] for i in range(200)])
    # the model z axis points everywhere: mean near 0, every octant hit
    assert np.abs(zs.mean(0)).max() < 0.2
    assert len({tuple(np.sign(z)) for z in zs}) == 8


def test_visible_fraction_analytic():
    K = np.array([[100.0, 0, 49.5], [0, 100, 49.5], [0, 0, 1]])
    X = np.array([[0, 0, 100.0], [1000, 0, 100.0]])   # second point projects far outside
    assert visible_fraction(K, 100, 100, X, []) == 0.5
    # a sphere between the camera and the first point hides it
    assert visible_fraction(K, 100, 100, X, [(np.array([0, 0, 50.0]), 5.0)]) == 0.0


def test_scene_kinds_table_and_the_configs_names_agree():
    """A kind is a module under scenes/ and a row of KINDS; config.SCENE_KINDS (which cannot import the samplers:
    they import the config) names the same kinds, and only the screen kind shows a background image."""
    from matting_render.config import SCENE_KINDS
    from matting_render.scenes.kinds import KINDS
    from matting_render.scenes.records import Scene

    assert tuple(KINDS) == SCENE_KINDS
    assert not Scene(0, []).keeps_rgb and Scene(0, []).kind == "screen"
