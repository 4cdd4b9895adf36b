"""Real Blender calibration renders at tiny sizes, checked against the exact refraction through a sphere."""
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from matting_render.crosscheck.analytic import sphere_refraction, sphere_rho
from matting_render.errors import InputError
from matting_render.matte.decode import decode_folder
from matting_render.matte.graycode import CodeSpace
from matting_render.matte.recipe import MatteRecipe
from matting_render.render.jobs import (
    MatteView,
    SceneImage,
    SceneObject,
    from_dict,
    render_calibration,
)
from matting_render.scenes.records import Light

W, H = 96, 72
RADIUS, CENTER, SCREEN = 50.0, [5.0, -3.0, 400.0], 700.0


@pytest.fixture(scope="module")
def sphere_ply(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "sphere.ply"
    # A fine smooth UV sphere: the analytic sphere's surface and normals to well under a pixel.
    trimesh.creation.uv_sphere(radius=RADIUS, count=[128, 256]).export(path)
    return path


@pytest.fixture(scope="module")
def renders(sphere_ply, tmp_path_factory):
    """Views in one Blender process: square pixels with an off-centre principal point, fx != fy, and the square
    camera at the ends of a glass IOR range (render.ior: [1.45, 1.60])."""
    root = tmp_path_factory.mktemp("frames")
    square = [[100.0, 0, 47.3], [0, 100.0, 35.8], [0, 0, 1]]
    Ks = {"square": (square, 1.5), "aspect": ([[110.0, 0, 44.6], [0, 95.0, 37.1], [0, 0, 1]], 1.5),
          "ior1.45": (square, 1.45), "ior1.60": (square, 1.60)}
    views = [MatteView(mesh_path=str(sphere_ply), R=np.eye(3).tolist(), t=CENTER, K=K, width=W, height=H,
                       out_dir=str(root / name), screen_depth=SCREEN, recipe=MatteRecipe(rho_samples=64), ior=ior)
             for name, (K, ior) in Ks.items()]
    info = render_calibration(views)
    return {name: (K, root / name, i, ior) for (name, (K, ior)), i in zip(Ks.items(), info, strict=True)}


@pytest.mark.blender
@pytest.mark.parametrize("name", ["square", "aspect", "ior1.45", "ior1.60"])
def test_sphere_matte_matches_exact_refraction(renders, name):
    K, folder, info, ior = renders[name]
    matte = decode_folder(folder)
    flow, valid, mask = sphere_refraction(K, W, H, CENTER, RADIUS, ior, SCREEN)
    # Silhouette: the camera reproduces K (principal point and aspect included) to the pixel.
    assert (matte.mask ^ mask).sum() <= 2
    # Outside the object the matte is known: zero flow, rho 1.
    assert not matte.flow[~matte.mask].any() and np.all(matte.rho[~matte.mask] == 1)
    inside = matte.mask & mask & matte.valid
    assert inside.sum() >= 0.9 * mask.sum()
    err = np.linalg.norm(matte.flow - flow, axis=-1)[inside]
    assert np.median(err) <= 0.25
    assert np.percentile(err, 95) <= 1.0
    rho = matte.rho[matte.mask]
    assert rho.min() > 0 and rho.max() <= 1
    # rho against the exact sum over all Fresnel branches, away from the silhouette's polygonal rim.
    cs = CodeSpace(W, H, 4, 64)
    exact = sphere_rho(K, W, H, CENTER, RADIUS, ior, SCREEN, (cs.extent("x"), cs.extent("y")))
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & matte.mask
    rho_err = (matte.rho - exact)[inner]
    assert abs(rho_err.mean()) <= 0.01, "no bias"
    assert np.median(np.abs(rho_err)) <= 0.06, "sample noise only"


@pytest.mark.blender
def test_render_writes_manifest_and_only_the_roi(renders):
    K, folder, info, _ = renders["square"]
    man = json.loads((folder / "manifest.json").read_text())
    x0, y0, x1, y1 = man["roi"]
    assert 0 < x0 < x1 < W and 0 < y0 < y1 < H, "the object's region, not the full frame"
    assert man["code"]["subpixel"] == 4 and man["packed"]
    # Packed frames: three patterns per render.
    n_patterns = 2 * (man["code"]["bits_x"] + man["code"]["bits_y"])
    assert len(man["frames"]) == -(-n_patterns // 3)
    # Stacked: every code frame, white and black in one render; then the principal path and the sampled rho.
    assert info["renders"] == 3
    assert man["renderer"]["frames_stacked"] and man["renderer"]["rho_noise_threshold"] > 0


@pytest.fixture(scope="module")
def recipes(sphere_ply, tmp_path_factory):
    """The same view three ways in one process: one render per frame with the Glass BSDF's rho (the recipe
    before issue 13), stacked frames with it, stacked frames with the split rho; rho at 16 samples each."""
    root = tmp_path_factory.mktemp("recipes")
    K = [[100.0, 0, 47.3], [0, 100.0, 35.8], [0, 0, 1]]
    base = MatteView(mesh_path=str(sphere_ply), R=np.eye(3).tolist(), t=CENTER, K=K, width=W, height=H,
                     out_dir="", screen_depth=SCREEN,
                     recipe=MatteRecipe(rho_samples=16, rho_noise_threshold=0.0))
    views = {"frames apart": dataclasses.replace(base, recipe=dataclasses.replace(
                 base.recipe, stack_frames=False, rho_estimator="glass")),
             "stacked": dataclasses.replace(base, recipe=dataclasses.replace(base.recipe, rho_estimator="glass")),
             "split": base}
    views = {k: dataclasses.replace(v, out_dir=str(root / k.replace(" ", "_"))) for k, v in views.items()}
    infos = render_calibration(list(views.values()))
    return K, {k: (decode_folder(v.out_dir), i) for (k, v), i in zip(views.items(), infos, strict=True)}


@pytest.mark.blender
def test_stacked_frames_decode_as_frames_rendered_apart(recipes):
    """A stack of see-through layers, one light group each, reads the code as separate renders do: the layers'
    depth offsets (bcommon.ScreenStack) let only rays that land within 0.03 mm of a texel edge decode to the
    neighbouring texel, as far from the exact landing point as the other."""
    K, r = recipes
    apart, stacked = r["frames apart"][0], r["stacked"][0]
    assert r["frames apart"][1]["renders"] == len(json.loads(
        (Path(r["frames apart"][1]["out_dir"]) / "manifest.json").read_text())["frames"]) + 3
    assert (apart.mask == stacked.mask).all()
    both = apart.valid & stacked.valid & apart.mask
    assert both.sum() >= 0.995 * (apart.valid & apart.mask).sum()
    d = np.linalg.norm(apart.flow - stacked.flow, axis=-1)[both]
    assert (d == 0).mean() >= 0.98 and d.max() <= 0.36     # one texel (0.25 px) along x, y or both
    flow, valid, _ = sphere_refraction(K, W, H, CENTER, RADIUS, 1.5, SCREEN)
    both &= valid
    e_apart, e_stacked = (np.linalg.norm(m.flow - flow, axis=-1)[both] for m in (apart, stacked))
    assert abs(np.median(e_stacked) - np.median(e_apart)) <= 0.01
    assert abs(np.percentile(e_stacked, 95) - np.percentile(e_apart, 95)) <= 0.02


@pytest.mark.blender
def test_split_rho_is_the_exact_rho_with_less_noise(recipes):
    """rho = the principal path's Fresnel transmittance (exact) + the reflected paths (sampled): against the exact
    sum over every Fresnel branch of the sphere, unbiased and with a fraction of the Glass BSDF's noise at the
    same samples."""
    K, r = recipes
    cs = CodeSpace(W, H, 4, 64)
    exact = sphere_rho(K, W, H, CENTER, RADIUS, 1.5, SCREEN, (cs.extent("x"), cs.extent("y")))
    _, _, mask = sphere_refraction(K, W, H, CENTER, RADIUS, 1.5, SCREEN)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    err = {k: (m.rho - exact)[inner & m.mask] for k, (m, _) in r.items()}
    assert abs(err["split"].mean()) <= 0.003
    assert np.abs(err["split"]).mean() <= 0.5 * np.abs(err["stacked"]).mean()
    assert np.abs(err["split"]).mean() <= 0.01


def view_of(mesh, tmp_path):
    return MatteView(mesh_path=str(mesh), R=np.eye(3).tolist(), t=[0, 0, 500],
                     K=[[100, 0, 48], [0, 100, 36], [0, 0, 1]], width=W, height=H, out_dir=str(tmp_path / "o"),
                     screen_depth=800)


def test_missing_mesh_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="nope.ply"):
        render_calibration([view_of(tmp_path / "nope.ply", tmp_path)])


def test_unknown_rho_estimator_is_refused_before_blender(tmp_path):
    mesh = tmp_path / "m.ply"
    trimesh.creation.icosphere(subdivisions=1, radius=10).export(mesh)
    view = dataclasses.replace(view_of(mesh, tmp_path), recipe=MatteRecipe(rho_estimator="exact"))
    with pytest.raises(InputError, match="rho_estimator must be 'split' or 'glass'"):
        render_calibration([view])


@pytest.mark.blender
def test_bad_mesh_comes_back_from_blender_as_input_error(tmp_path):
    """Found by the script inside Blender: the error record in the result file, not stderr, carries it."""
    bad = tmp_path / "garbage.ply"
    bad.write_bytes(b"ply\nformat nonsense\n\x00\x01")
    work = tmp_path / "work"
    with pytest.raises(InputError) as e:
        render_calibration([view_of(bad, tmp_path)], work_dir=work)
    assert e.value.path == str(bad) and e.value.problem.startswith("cannot read mesh")
    assert json.loads((work / "render_calibration_result.json").read_text()) == {
        "error": {"path": str(bad), "problem": e.value.problem}}
    assert (work / "render_calibration_job.json").is_file()


def test_jobs_round_trip_and_refuse_unknown_keys():
    img = SceneImage(out_dir="o", K=np.eye(3).tolist(), width=4, height=3, screen_depth=700, background="b.png",
                     world_color=[0.1, 0.2, 0.3], world_strength=1, rgb_samples=8, denoise=True,
                     objects=[SceneObject("m.ply", np.eye(3).tolist(), [0, 0, 500], 1.5)],
                     lights=[Light([0, 0, 0], 20.0, [1, 1, 1])])
    d = json.loads(json.dumps(dataclasses.asdict(img)))
    back = from_dict(SceneImage, d)
    assert back == img and isinstance(back.objects[0], SceneObject) and isinstance(back.lights[0], Light)
    assert type(back.screen_depth) is float and back.max_bounces == 16   # the default lives in the dataclass
    with pytest.raises(InputError, match=r"job\.objects\[0\].*unknown SceneObject keys: colour"):
        from_dict(SceneImage, dict(d, objects=[dict(d["objects"][0], colour=1)]), "job")
    with pytest.raises(InputError, match="missing MatteView keys: out_dir"):
        from_dict(MatteView, {k: v for k, v in dataclasses.asdict(view_of("m.ply", Path("."))).items()
                              if k != "out_dir"})
