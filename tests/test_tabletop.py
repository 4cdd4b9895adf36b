"""Tabletop scenes (issue 14, in progress): bodies dropped on a table by Blender's rigid-body world, cameras on a
shell around them."""
from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_coco import check_coco_file

from matting_render.dataset.models import centre, procedural
from matting_render.errors import InputError
from matting_render.geometry import project_posed
from matting_render.scenes.tabletop import camera_on_shell, drop_poses, posed_vertices, sample_camera, settle

TABLE_HALF = 400.0


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """Three glass stand-ins (a bottle rolls, a mug has a handle, a cup) and two boxes as distractors."""
    tmp = tmp_path_factory.mktemp("bodies")
    out = []
    for name in ["bottle_0", "mug_0", "cup_0"]:
        m = centre(procedural(name)[0])
        m.export(tmp / f"{name}.ply")
        out.append((str(tmp / f"{name}.ply"), m))
    for j, ext in enumerate([[40, 30, 25], [30, 30, 60]]):
        m = trimesh.creation.box(extents=ext)
        m.export(tmp / f"box{j}.ply")
        out.append((str(tmp / f"box{j}.ply"), m))
    return out


@pytest.fixture(scope="module")
def settled(meshes):
    bodies = drop_poses(meshes, np.random.default_rng(0), 150.0)
    return bodies, settle(bodies, TABLE_HALF)


def test_camera_on_the_shell_looks_at_the_target():
    target = np.array([10.0, -20.0, 30.0])
    for az, el, roll in [(0, 30, 0), (135, 60, 15), (250, 89.9, -40), (40, 90, 0)]:
        R, t = camera_on_shell(target, 500.0, az, el, roll)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R @ target + t, [0, 0, 500.0])            # on the optical axis, 500 mm ahead
        eye = -R.T @ t
        assert np.isclose(np.degrees(np.arcsin((eye - target)[2] / 500.0)), el)
    R, t = camera_on_shell(target, 500.0, 0, 30, 0)                 # roll 0: the world's up is the image's up
    up = project_posed([[500, 0, 320], [0, 500, 240], [0, 0, 1]], R, t, np.array([target, target + [0, 0, 50]]))
    assert up[1, 1] < up[0, 1] and np.isclose(up[1, 0], up[0, 0])


def test_sampled_cameras_keep_every_point_in_the_image():
    K = [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]
    pts = np.array([[-80, -60, 0], [90, 70, 0], [0, 0, 120], [60, -90, 40]], float)
    rng = np.random.default_rng(4)
    for _ in range(20):
        R, t = sample_camera(rng, K, 640, 480, pts.mean(0), pts, (500, 900), (20, 70), (-30, 30), margin_px=8)
        uv = project_posed(K, R, t, pts)
        assert (uv >= 8).all() and (uv <= [631, 471]).all()


def test_impossible_camera_ranges_are_one_line_errors():
    K = [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]
    pts = np.array([[-300, -300, 0], [300, 300, 0]], float)
    rng = np.random.default_rng(0)
    for kw, msg in [(dict(distance_mm=(900, 500)), "distance_mm: min 900 > max 500"),
                    (dict(elevation_deg=(20, 95)), r"elevation_deg: \[20, 95\] is outside \[-90.0, 90.0\]"),
                    (dict(distance_mm=(100, 150)), "no camera at 100-150 mm")]:
        args = dict(distance_mm=(500, 900), elevation_deg=(20, 70), where="tabletop.yaml") | kw
        with pytest.raises(InputError, match=msg) as e:
            sample_camera(rng, K, 640, 480, pts.mean(0), pts, **args)
        assert e.value.path == "tabletop.yaml"


def test_drop_poses_start_apart_above_the_table(meshes):
    bodies = drop_poses(meshes, np.random.default_rng(2), 150.0, drop_mm=20.0)
    for b, (_, m) in zip(bodies, meshes, strict=True):
        assert np.isclose(posed_vertices(b, m)[:, 2].min(), 20.0)
    for i in range(len(bodies)):
        for j in range(i):
            vi, vj = posed_vertices(bodies[i], meshes[i][1]), posed_vertices(bodies[j], meshes[j][1])
            assert trimesh.boolean.intersection([trimesh.Trimesh(vi, meshes[i][1].faces),
                                                 trimesh.Trimesh(vj, meshes[j][1].faces)],
                                                engine="manifold").volume < 1e-6


def test_an_area_too_small_for_the_bodies_is_refused(meshes):
    with pytest.raises(InputError, match="do not fit apart on a 40 mm square drop area"):
        drop_poses(meshes, np.random.default_rng(0), 20.0)


@pytest.mark.blender
def test_settled_bodies_rest_on_the_table_without_interpenetrating(meshes, settled):
    _, (rest, info) = settled
    assert info["settled"] and info["frames"] < 600
    posed = [trimesh.Trimesh(posed_vertices(b, m), m.faces) for b, (_, m) in zip(rest, meshes, strict=True)]
    for p in posed:
        # on the table (Bullet's 0.2 mm collision margin), not beside it or below it
        assert 0.0 <= p.vertices[:, 2].min() <= 0.5
        assert np.abs(p.vertices[:, :2]).max() < TABLE_HALF
    for i in range(len(posed)):
        for j in range(i):
            inter = trimesh.boolean.intersection([posed[i], posed[j]], engine="manifold")
            assert inter.volume < 1e-3, (i, j, inter.volume)


@pytest.mark.blender
def test_the_same_seed_gives_the_same_poses(meshes, settled):
    bodies, (rest, _) = settled
    again, _ = settle(drop_poses(meshes, np.random.default_rng(0), 150.0), TABLE_HALF)
    assert [b.t for b in drop_poses(meshes, np.random.default_rng(0), 150.0)] == [b.t for b in bodies]
    for a, b in zip(rest, again, strict=True):
        assert np.allclose(a.R, b.R, atol=1e-9) and np.allclose(a.t, b.t, atol=1e-6)


@pytest.mark.blender
def test_tabletop_image_masks_visibility_and_the_unoccluded_matte(tmp_path):
    """Two glass balls on a table, the front one hiding part of the rear one, under a sky and an area light.
    The index pass gives the rear ball's visible mask without the front ball's pixels; its amodal mask and its
    matte (rendered alone in the calibration setup) are the whole silhouette."""
    import dataclasses

    from matting_render.matte.decode import decode_folder
    from matting_render.render.jobs import MatteView, SceneImage, SceneObject, render_calibration, run_blender_script
    from matting_render.scenes.records import AreaLight, Tabletop

    W, H, K = 160, 120, [[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]]
    ball = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=4, radius=30.0).export(ball)
    R_ct, t_ct = camera_on_shell([0.0, 40.0, 30.0], 400.0, -90.0, 10.0)
    centres = [np.array([0.0, 0.0, 30.0]), np.array([0.0, 80.0, 30.0])]          # front, rear
    objects = [SceneObject(str(ball), R_ct.tolist(), (R_ct @ c + t_ct).tolist(), 1.5) for c in centres]
    table = Tabletop(R=R_ct.tolist(), t=t_ct.tolist(), half_mm=400.0, colors=[[0.6, 0.4, 0.2], [0.3, 0.2, 0.1]],
                     roughness=0.5, texture_cells_per_m=20.0, sun_elevation_deg=40.0, sun_azimuth_deg=30.0,
                     sky_strength=0.5, area_lights=[AreaLight([200.0, -300.0, 600.0], 300.0, 80.0, [1, 1, 1])])
    img = SceneImage(out_dir=str(tmp_path / "img"), K=K, width=W, height=H, screen_depth=0.0, background="",
                     world_color=[0, 0, 0], world_strength=0.0, rgb_samples=8, denoise=False, objects=objects,
                     tabletop=table)
    run_blender_script("render_scene.py", {"images": [dataclasses.asdict(img)]})
    raw = np.load(tmp_path / "img" / "raw.npz")
    idx = raw["index"]
    assert {1, 2, 2000} <= set(np.unique(idx).tolist())
    assert (raw["position"][idx == 2000][:, 2] > 0).all()              # the table is in the depth
    assert np.isfinite(raw["rgb"]).all() and raw["rgb"][idx == 2000].mean() > 0.01
    visib_rear, amodal_rear = idx == 2, raw["amodal_index_1"] == 2
    hidden = amodal_rear & ~visib_rear
    assert visib_rear.sum() > 50 and hidden.sum() > 50
    assert not (visib_rear & ~amodal_rear).any()
    assert (idx[hidden] == 1).all()                                      # hidden by the front ball, nothing else
    view = MatteView(mesh_path=str(ball), R=objects[1].R, t=objects[1].t, K=K, width=W, height=H,
                     out_dir=str(tmp_path / "matte"), screen_depth=float(objects[1].t[2]) + 150.0)
    render_calibration([view])
    matte = decode_folder(view.out_dir)
    assert (matte.mask ^ amodal_rear).sum() <= 2


def _assets(folder):
    """A red/blue checker photo, a constant environment map (linear 0.25, 0.5, 0.125: exact in
    Radiance RGBE) and a torus mesh (mm)."""
    import cv2

    for sub in ("tex", "hdri", "mesh"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    checker = np.zeros((64, 64, 3), np.uint8)
    checker[:32, :32] = checker[32:, 32:] = (0, 0, 255)       # BGR: red
    checker[:32, 32:] = checker[32:, :32] = (255, 0, 0)       # blue
    cv2.imwrite(str(folder / "tex" / "checker.png"), checker)
    cv2.imwrite(str(folder / "hdri" / "flat.hdr"), np.full((8, 16, 3), (0.125, 0.5, 0.25), np.float32))
    trimesh.creation.torus(30.0, 10.0).export(folder / "mesh" / "torus.ply")
    return folder


@pytest.mark.blender
def test_tabletop_assets_photo_table_environment_map_mesh_distractor_and_walls(tmp_path):
    """A photo on the table (both checker colours show), an environment map seen as it is where rays leave the
    scene (x its strength), a mesh distractor whose index-pass silhouette is its z-buffered mesh, and walls that
    close the view where the sky was."""
    import dataclasses

    from matting_render.depth_render import mesh_arrays, render_depth
    from matting_render.render.jobs import SceneImage, run_blender_script
    from matting_render.scenes.records import AreaLight, Distractor, Tabletop, distractor_mesh

    assets = _assets(tmp_path / "assets")
    W, H, K = 160, 120, [[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]]
    R_ct, t_ct = camera_on_shell([0.0, 0.0, 30.0], 400.0, -90.0, 10.0)
    torus = Distractor("mesh", [80.0, 80.0, 20.0], R_ct.tolist(), (R_ct @ [0.0, -60.0, 10.0] + t_ct).tolist(),
                       [0.8, 0.8, 0.8], roughness=0.3, metallic=1.0, mesh_path=str(assets / "mesh" / "torus.ply"))
    raw = {}
    for walls in (False, True):
        table = Tabletop(R=R_ct.tolist(), t=t_ct.tolist(), half_mm=400.0, colors=[[0.5] * 3, [0.5] * 3],
                         roughness=0.5, texture_cells_per_m=20.0, sun_elevation_deg=40.0, sun_azimuth_deg=30.0,
                         sky_strength=0.5, area_lights=[AreaLight([200.0, -300.0, 600.0], 300.0, 80.0, [1, 1, 1])],
                         texture=str(assets / "tex" / "checker.png"), texture_tile_mm=200.0, walls=walls,
                         hdri=str(assets / "hdri" / "flat.hdr"), hdri_rotation_deg=70.0, hdri_strength=2.0)
        img = SceneImage(out_dir=str(tmp_path / f"img{walls}"), K=K, width=W, height=H, screen_depth=0.0,
                         background="", world_color=[0, 0, 0], world_strength=0.0, rgb_samples=4, denoise=False,
                         objects=[], distractors=[torus], tabletop=table)
        run_blender_script("render_scene.py", {"images": [dataclasses.asdict(img)]})
        raw[walls] = np.load(tmp_path / f"img{walls}" / "raw.npz")
    idx, rgb = raw[False]["index"], raw[False]["rgb"]
    sky = (idx == 0)
    inner = sky[1:-1, 1:-1] & sky[:-2, 1:-1] & sky[2:, 1:-1] & sky[1:-1, :-2] & sky[1:-1, 2:]
    assert inner.sum() > 0.1 * W * H
    assert np.allclose(rgb[1:-1, 1:-1][inner], [0.5, 1.0, 0.25], atol=1e-4)   # the map x 2, rotation aside
    table = rgb[idx == 2000]
    red, blue = table[:, 0] > 2 * table[:, 2], table[:, 2] > 2 * table[:, 0]
    assert red.mean() > 0.15 and blue.mean() > 0.15
    expect = render_depth(mesh_arrays(distractor_mesh(torus)), torus.R, torus.t, K, W, H) > 0
    assert expect.sum() > 100 and ((idx == 1000) ^ expect).sum() <= 0.03 * expect.sum() + 4
    assert (raw[True]["index"] == 0).sum() == 0 and (raw[True]["index"] == 1000).sum() == (idx == 1000).sum()


@pytest.mark.blender
def test_room_surroundings_leave_no_ray_in_the_void(tmp_path):
    """A floor to the horizon and the bank's looks (scenes/textures.py) on table, walls and floor: every ray that
    hits nothing points above the table's horizon (the physical sky's lower half renders black: before the floor,
    a low camera saw it beyond the table), and the textured surfaces are not flat."""
    import dataclasses

    from matting_render.render.jobs import SceneImage, run_blender_script
    from matting_render.scenes.records import AreaLight, Tabletop
    from matting_render.scenes.textures import HELD_OUT, PROCEDURAL, bank_photos, draw_texture

    photos = bank_photos()
    assert photos and not any(Path(p).stem in HELD_OUT for p in photos)
    rng = np.random.default_rng(3)
    looks = [draw_texture(rng, photos) for _ in range(40)]
    assert {lk["kind"] for lk in looks} > {"photo"} and all(Path(lk["path"]).is_file()
                                                            for lk in looks if lk["kind"] == "photo")
    assert draw_texture(np.random.default_rng(3), photos) == looks[0]           # seeded
    photo = next(lk for lk in looks if lk["kind"] == "photo")
    kinds = {lk["kind"]: lk for lk in looks if lk["kind"] != "photo"}
    assert set(kinds) == set(PROCEDURAL)        # every procedural kind builds in Blender (walls, floor, table)
    W, H, K = 160, 120, [[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]]
    R_ct, t_ct = camera_on_shell([0.0, 0.0, 30.0], 700.0, -90.0, 12.0)
    for n, walls in enumerate((False, True, True, True)):
        wall_look, floor_look = kinds[PROCEDURAL[2 * n % 6]], kinds[PROCEDURAL[(2 * n + 1) % 6]]
        table = Tabletop(R=R_ct.tolist(), t=t_ct.tolist(), half_mm=300.0, colors=[[0.5] * 3, [0.5] * 3],
                         roughness=0.5, texture_cells_per_m=20.0, sun_elevation_deg=40.0, sun_azimuth_deg=30.0,
                         sky_strength=0.03, area_lights=[AreaLight([200.0, -300.0, 600.0], 300.0, 80.0, [1, 1, 1])],
                         walls=walls, floor=True, table_look=photo if n < 2 else kinds[PROCEDURAL[n]],
                         wall_look=wall_look, floor_look=floor_look)
        img = SceneImage(out_dir=str(tmp_path / f"img{n}"), K=K, width=W, height=H, screen_depth=0.0,
                         background="", world_color=[0, 0, 0], world_strength=0.0, rgb_samples=4, denoise=False,
                         objects=[], tabletop=table)
        run_blender_script("render_scene.py", {"images": [dataclasses.asdict(img)]})
        raw = np.load(tmp_path / f"img{n}" / "raw.npz")
        v, u = np.mgrid[0:H, 0:W]
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(np.array(K)).T @ R_ct   # table frame
        up = rays[..., 2] / np.linalg.norm(rays, axis=-1)
        nothing = raw["index"] == 0
        assert not (nothing & (up < -0.01)).any()          # below the horizon, every ray hits the room
        assert (raw["index"] == 2000).mean() > 0.5 and np.isfinite(raw["rgb"]).all()
        room = raw["rgb"][raw["index"] == 2000]
        assert room.std(0).mean() > 0.02 and (room.max(-1) > 0.02).mean() > 0.9


@pytest.fixture(scope="module")
def tabletop_dataset(tmp_path_factory):
    """`matting-render render` of a tiny tabletop config: 2 images of 2 glass objects and two mesh distractors from
    a folder, a photo on the table, an environment map and walls."""
    import subprocess
    import sys
    from pathlib import Path

    import yaml

    repo = Path(__file__).resolve().parent.parent
    tmp = tmp_path_factory.mktemp("tabletop")
    data = yaml.safe_load((repo / "configs" / "datasets" / "demo.yaml").read_text())
    data["splits"] = {"train_pbr": {"views": 2, "seed": 1}}
    data["scene"] = {"kind": "tabletop", "distance_mm": [450, 550], "elevation_deg": [30, 50],
                     "objects_per_image": [2, 2], "distractors": [1, 1], "min_visible_fraction": 0.3,
                     "screen_offset_mm": 100, "drop_area_mm": 150, "walls": True}
    assets = _assets(tmp / "assets")
    data["scene"].update(table_textures_dir=str(assets / "tex"), hdri_dir=str(assets / "hdri"),
                         distractors_dir=str(assets / "mesh"), distractors=[2, 2])
    data["render"].update(rgb_samples=4, rho_samples=8)
    cfg = tmp / "tabletop.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp / "ds"
    r = subprocess.run([sys.executable, "-m", "matting_render.cli", "render", "--config", str(cfg), "--out",
                        str(out)], capture_output=True, text=True, cwd=repo)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.mark.blender
def test_tabletop_dataset_ground_truth(tabletop_dataset):
    """Every glass object in scene_gt; mask_visib inside mask; visib_fract = visible / all pixels exactly; the
    table in the depth; scene_rfa marks the images tabletop (the loader then keeps their RGB)."""
    import json

    from matting_render import bop

    inst = list(bop.instances(tabletop_dataset))
    assert len(inst) == 4 and {i.im_id for i in inst} == {0, 1}
    for i in inst:
        mask, visib = bop.read_mask(i.path("mask")), bop.read_mask(i.path("mask_visib"))
        assert visib.sum() > 0 and not (visib & ~mask).any()
        assert i.info["px_count_visib"] == int(visib.sum())
        assert np.isclose(i.info["visib_fract"], i.info["px_count_visib"] / i.info["px_count_all"])
        assert i.rfa["scene"] == "tabletop"
        matte = bop.read_matte(i)
        assert (matte.mask ^ mask).sum() <= 0.02 * mask.sum() + 4    # the matte is the unoccluded object
    assert (bop.read_depth_mm(inst[0]) > 0).mean() > 0.5        # the table fills most of the view
    assert check_coco_file(tabletop_dataset, tabletop_dataset / "train_pbr" / "000000") == 4
    gt = json.loads((tabletop_dataset / "train_pbr" / "000000" / "scene_gt.json").read_text())
    assert all(len(v) == 2 for v in gt.values())


@pytest.mark.blender
def test_the_loader_keeps_a_tabletop_images_rgb(tabletop_dataset):
    """Background replacement through the matte (bg_replace 1) leaves tabletop crops as rendered."""
    import torch

    from reflow6d import data as D

    kw = dict(input_res=64, color_jitter=0.0, dzi_scale=0, dzi_shift=0)
    aug = D.BOPMatteDataset(tabletop_dataset, [1, 2], D.DataConfig(augment=True, bg_replace=1.0, **kw))
    plain = D.BOPMatteDataset(tabletop_dataset, [1, 2], D.DataConfig(augment=False, **kw))
    assert len(aug) == 4
    for i in range(len(aug)):
        assert torch.equal(aug[i]["img"], plain[i]["img"])
