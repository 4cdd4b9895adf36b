"""Shading normals (matting_render/normals.py): smooth within surfaces, split at creases, a file's normals kept
unless averaged over a crease; glass with flat faces and sharp edges (a plate, a capped cylinder) rendered by
Blender and traced by Mitsuba against the exact refraction (matting_render/analytic.py), and cross-checked."""
import contextlib
import io as pyio
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml

from matting_render.config import parse_config
from matting_render.crosscheck.analytic import box_refraction, cylinder_refraction, plate_flow, plate_shift
from matting_render.dataset import models
from matting_render.errors import InputError
from matting_render.render import normals
from matting_render.render.normals import read_shading_mesh, shading_mesh

CONFIGS = Path(__file__).resolve().parent.parent / "configs" / "datasets"


def _corner_face_normals(s):
    """The face normal at each corner of a ShadingMesh, (m, 3, 3)."""
    fn, _ = normals.face_geometry(s.vertices, s.faces)
    return np.repeat(fn[:, None], 3, axis=1)


def _box(size=(60.0, 40.0, 14.0)):
    return trimesh.creation.box(extents=size)


# ----------------------------------------------------------------------------------------------- the function
def test_cube_without_normals_splits_into_24_vertices_with_face_normals():
    b = _box((20.0, 20.0, 20.0))
    assert len(b.vertices) == 8
    s = shading_mesh(b.vertices, b.faces)
    assert len(s.vertices) == 24 and s.replaced == 0
    assert np.array_equal(s.normals[s.faces], _corner_face_normals(s))       # exactly, every corner
    assert np.array_equal(s.vertices[s.faces], b.vertices[b.faces])          # same triangles, same winding


def test_smooth_sphere_keeps_averaged_normals():
    sp = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    s = shading_mesh(sp.vertices, sp.faces)
    assert len(s.vertices) == len(sp.vertices) and np.array_equal(s.faces, sp.faces)
    assert np.allclose(s.normals, sp.vertex_normals, atol=1e-12)              # trimesh's (corner-angle) weights
    given = shading_mesh(sp.vertices, sp.faces, sp.vertex_normals)
    assert given.replaced == 0 and np.array_equal(given.normals, sp.vertex_normals)   # kept as they are


def test_flat_region_normal_equals_its_face_normal_exactly():
    """A subdivided plate: every vertex inside a face, and every split copy on its rim, has the face normal."""
    b = _box().subdivide().subdivide()
    s = shading_mesh(b.vertices, b.faces)
    assert np.array_equal(s.normals[s.faces], _corner_face_normals(s))
    tilted = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])[:3, :3]
    s = shading_mesh(b.vertices @ tilted.T, b.faces)
    assert np.abs(s.normals[s.faces] - _corner_face_normals(s)).max() < 1e-12


def test_cylinder_caps_split_and_side_smooth():
    c = trimesh.creation.cylinder(radius=18.0, height=30.0, sections=48)
    s = shading_mesh(c.vertices, c.faces)
    assert len(s.vertices) == 2 + 4 * 48                      # cap centres; each rim vertex on its cap and side
    cap = np.abs(s.vertices[:, 2]) == 15.0
    on_cap = np.abs(s.normals[:, 2]) == 1.0
    side = ~on_cap
    assert on_cap.sum() == 2 + 2 * 48 and (cap | ~on_cap).all()
    radial = s.vertices[side, :2] / np.linalg.norm(s.vertices[side, :2], axis=1, keepdims=True)
    assert np.abs(s.normals[side, 2]).max() < 1e-12 and np.abs(s.normals[side, :2] - radial).max() < 1e-9


def test_crease_threshold_decides_smooth_or_sharp():
    """Two faces of a roof meeting at a 20 deg dihedral: smooth at the default 30 deg, sharp at 10 deg."""
    a = np.radians(10.0)
    V = np.array([[-1, 0, 0], [0, -1, 0], [0, 1, 0], [1, 0, 0]], float)
    V[[0, 3], 2] = -np.tan(a)
    F = np.array([[0, 1, 2], [2, 1, 3]])
    assert len(shading_mesh(V, F).vertices) == 4
    assert len(shading_mesh(V, F, crease_deg=10.0).vertices) == 6


def test_a_sliver_along_a_crease_does_not_smooth_across_it():
    """A zero-area triangle (a T-junction's, as CAD tessellators leave) between two faces meeting at 90 deg."""
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, -1], [1, 0, -1], [0.5, 0, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3], [1, 0, 6], [0, 4, 6], [6, 4, 5], [6, 5, 1]])
    s = shading_mesh(V, F)
    fn = _corner_face_normals(s)
    flat = np.r_[0:2, 3:6]                                     # every face but the sliver
    assert np.array_equal(s.normals[s.faces[flat]], fn[flat])
    assert np.isfinite(s.normals).all()


def test_normals_averaged_over_a_crease_are_found_and_replaced():
    b = _box()
    s = shading_mesh(b.vertices, b.faces, b.vertex_normals)        # 8 corners, each the mean of 3 faces
    assert s.replaced == 8
    ref = shading_mesh(b.vertices, b.faces)
    assert np.array_equal(s.vertices, ref.vertices) and np.array_equal(s.normals, ref.normals)
    # area-weighted means (another exporter's) lean towards the big faces but are still off the sides
    area = np.zeros((8, 3))
    np.add.at(area, b.faces.ravel(), np.repeat(b.face_normals * b.area_faces[:, None], 3, axis=0))
    assert shading_mesh(b.vertices, b.faces, area).replaced == 8


def test_split_files_keep_their_normals():
    """A file that splits its vertices itself (one vn per face) is shaded as it says, nothing replaced."""
    b = _box()
    V = b.vertices[b.faces].reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    N = np.repeat(b.face_normals, 3, axis=0)
    s = shading_mesh(V, F, N)
    assert s.replaced == 0 and np.array_equal(s.normals, N) and np.array_equal(s.faces, F)


def test_unwelded_triangles_smooth_across_shared_positions():
    """STL-like soup (three own vertices per face, no normals): edges are matched by position."""
    sp = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    s = shading_mesh(sp.vertices[sp.faces].reshape(-1, 3), np.arange(3 * len(sp.faces)).reshape(-1, 3))
    assert len(s.vertices) == len(sp.vertices)
    mine, theirs = np.lexsort(s.vertices.T), np.lexsort(sp.vertices.T)      # both by position
    assert np.array_equal(s.vertices[mine], sp.vertices[theirs])
    assert np.allclose(s.normals[mine], sp.vertex_normals[theirs], atol=1e-12)


# ----------------------------------------------------------------------------------------------- files
def _write_obj(path, mesh, normals_=None):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices]
    if normals_ is None:
        lines += ["f " + " ".join(str(i + 1) for i in f) for f in mesh.faces]
    else:
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in normals_]
        lines += ["f " + " ".join(f"{i + 1}//{i + 1}" for i in f) for f in mesh.faces]
    Path(path).write_text("\n".join(lines) + "\n")
    return path


def test_files_with_averaged_normals_warn_once_naming_the_file(tmp_path, capsys):
    b = _box()
    obj = _write_obj(tmp_path / "plate_vn.obj", b, b.vertex_normals)
    ply = tmp_path / "plate_n.ply"
    ply.write_bytes(trimesh.exchange.ply.export_ply(b, vertex_normal=True))
    for path in (obj, ply, obj):
        s = read_shading_mesh(path)
        assert len(s.vertices) == 24 and s.replaced == 8
    err = capsys.readouterr().err.splitlines()
    assert err == [normals.replaced_warning(obj, 8, 30.0), normals.replaced_warning(ply, 8, 30.0)]
    assert err[0].startswith(f"warning: {obj}: 8 vertex normals are averaged over creases")
    plain = read_shading_mesh(_write_obj(tmp_path / "plate.obj", b))
    assert plain.replaced == 0 and len(plain.vertices) == 24 and capsys.readouterr().err == ""


def test_file_normals_are_read_from_ply_and_obj(tmp_path):
    sp = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    N = sp.vertex_normals + 0.01                  # deliberately not trimesh's: they must come from the file
    ply = tmp_path / "s.ply"
    ply.write_bytes(trimesh.exchange.ply.export_ply(trimesh.Trimesh(sp.vertices, sp.faces, vertex_normals=N,
                                                                     process=False), vertex_normal=True))
    s = read_shading_mesh(ply)
    assert np.allclose(s.normals, N / np.linalg.norm(N, axis=1, keepdims=True), atol=1e-6)
    s = read_shading_mesh(_write_obj(tmp_path / "s.obj", sp, N))
    assert np.allclose(s.normals, N / np.linalg.norm(N, axis=1, keepdims=True), atol=1e-6)


def _config(tmp_path, objects, **render):
    data = yaml.safe_load((CONFIGS / "demo.yaml").read_text())
    data["objects"] = objects
    data["render"].update(render)
    return parse_config(data, tmp_path / "c.yaml")


def test_written_models_carry_the_shading_normals(tmp_path, capsys):
    """`render`'s model files: a CAD box without normals is written split, with face normals; the stand-ins keep
    their smooth normals (the bottle bit for bit) and split only at real creases (the mug's handle joint)."""
    b = _box()
    _write_obj(tmp_path / "plate.obj", b)
    _write_obj(tmp_path / "plate_vn.obj", b, b.vertex_normals)
    cfg = _config(tmp_path, [{"name": "plate", "file": "plate.obj"}, {"name": "plate_vn", "file": "plate_vn.obj"},
                             "bottle_0", "mug_0"])
    ms = models.write_models(cfg, tmp_path / "out")
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "plate_vn.obj: 8 vertex normals are averaged" in err
    for obj_id in (1, 2):
        s = read_shading_mesh(tmp_path / "out" / "models" / f"obj_{obj_id:06d}.ply")
        assert len(s.vertices) == 24 and s.replaced == 0
        assert np.abs(s.normals[s.faces] - _corner_face_normals(s)).max() < 1e-6    # float32 in the file
    bottle = centre_of("bottle_0")
    written = read_shading_mesh(tmp_path / "out" / "models" / "obj_000003.ply")
    assert np.array_equal(ms[2].mesh.vertices, bottle.vertices)
    assert np.allclose(written.normals, bottle.vertex_normals, atol=1e-6) and written.replaced == 0
    mug = centre_of("mug_0")
    assert 0 < len(ms[3].mesh.vertices) - len(mug.vertices) < 0.02 * len(mug.vertices)
    assert capsys.readouterr().err == ""       # reading the written files back warns about nothing


def centre_of(name):
    return models.centre(models.procedural(name)[0])


@pytest.mark.parametrize("name,most", [("ball_0", 0), ("bottle_0", 0), ("cup_0", 0), ("bowl_0", 0), ("vase_0", 0),
                                       ("tree_0", 0), ("heart_0", 10), ("mug_0", 150)])
def test_stand_ins_split_only_at_real_creases(name, most):
    """Rounded profiles keep the smooth normals everywhere; the mug's handle meets its wall at 80-92 deg (about
    100 vertices), the heart has two cusps."""
    m = centre_of(name)
    replaced = shading_mesh(m.vertices, m.faces, m.vertex_normals).replaced
    assert replaced <= most and (replaced > 0 or name != "mug_0")


def test_cad_file_split_for_its_normals_is_closed_and_kept(tmp_path):
    """An OBJ whose faces carry their own vn (the right way to export sharp edges): welded by position for the
    watertight check (it was refused), shaded as the file says."""
    b = _box()
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in b.vertices] + [f"vn {x!r} {y!r} {z!r}" for x, y, z in b.face_normals]
    lines += ["f " + " ".join(f"{v + 1}//{i + 1}" for v in f) for i, f in enumerate(b.faces)]
    (tmp_path / "box.obj").write_text("\n".join(lines) + "\n")
    (m,) = models.build_models(_config(tmp_path, [{"name": "box", "file": "box.obj"}]))
    s = shading_mesh(m.mesh.vertices, m.mesh.faces, m.mesh.vertex_normals)
    assert s.replaced == 0 and np.array_equal(s.normals[s.faces], _corner_face_normals(s))


def test_crease_deg_config_key_is_validated(tmp_path):
    assert _config(tmp_path, ["bottle_0"]).render.crease_deg == 30.0
    assert _config(tmp_path, ["bottle_0"], crease_deg=45).render.crease_deg == 45.0
    for bad in (-1, 181, "sharp", float("nan")):
        with pytest.raises(InputError, match="render.crease_deg"):
            _config(tmp_path, ["bottle_0"], crease_deg=bad)


# ----------------------------------------------------------------------------------------------- exact refraction
W, H = 160, 120
K = np.array([[220.0, 0.0, 79.5], [0.0, 220.0, 59.5], [0.0, 0.0, 1.0]])
PLATE, SCREEN, IOR, MARGIN = (60.0, 40.0, 14.0), 600.0, 1.5, 64
T = [3.0, -2.0, 300.0]
R_PLATE = cv2.Rodrigues(np.array([0.6, -0.35, 0.2]))[0]      # 40 deg from face-on: the sides show
R_CYL = cv2.Rodrigues(np.array([0.9, 0.3, 0.0]))[0]          # side and one cap in view
CYL_R, CYL_L = 18.0, 30.0


def test_box_refraction_is_the_lateral_shift_through_parallel_faces():
    """Through a plate wider than the view every ray crosses the two big faces: d sin(theta - theta_t) /
    cos(theta_t), parallel to itself; and down a cylinder's axis its caps are such faces too."""
    assert plate_shift(14.0, 0.0, 1.5) == 0.0
    assert np.isclose(plate_shift(14.0, np.radians(35.0), 1.5), 3.2842, atol=1e-4)
    flow, valid, mask = box_refraction(K, W, H, R_PLATE, T, (2000.0, 2000.0, 14.0), IOR, SCREEN)
    assert mask.all() and valid.all()
    assert np.abs(flow - plate_flow(K, W, H, R_PLATE[:, 2], 14.0, IOR, SCREEN)).max() < 1e-5
    flow, valid, _ = cylinder_refraction(K, W, H, np.eye(3), T, 60.0, 14.0, IOR, SCREEN)
    assert valid.sum() > 5000
    assert np.abs(flow - plate_flow(K, W, H, [0, 0, 1], 14.0, IOR, SCREEN))[valid].max() < 1e-5


def _exact(name):
    """Exact flow, valid (inside the code area, as a Gray-code screen with MARGIN decodes) and mask."""
    if name == "plate":
        flow, valid, mask = box_refraction(K, W, H, R_PLATE, T, PLATE, IOR, SCREEN)
    else:
        flow, valid, mask = cylinder_refraction(K, W, H, R_CYL, T, CYL_R, CYL_L, IOR, SCREEN)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    qu, qv = u + flow[..., 0], v + flow[..., 1]
    valid &= (qu >= -0.5 - MARGIN) & (qu <= W - 0.5 + MARGIN) & (qv >= -0.5 - MARGIN) & (qv <= H - 0.5 + MARGIN)
    return np.where(valid[..., None], flow, 0.0), valid, mask


def _near_cap(R):
    """Pixels whose ray enters through the cap facing the camera (its projected disc)."""
    z = CYL_L / 2 * (1 if (R.T @ -np.asarray(T))[2] > 0 else -1)
    phi = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    rim = np.c_[CYL_R * np.cos(phi), CYL_R * np.sin(phi), np.full_like(phi, z)] @ R.T + T
    q = rim @ K.T
    poly = np.round(q[:, :2] / q[:, 2:] * 16).astype(np.int32)
    img = np.zeros((H, W), np.uint8)
    cv2.fillPoly(img, [poly], 1, shift=4)
    return img.astype(bool)


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """The plate as CAD exports it (OBJ, 8 shared corners, no normals) and the cylinder as trimesh wrote models
    before (PLY with its normals averaged over the rims)."""
    root = tmp_path_factory.mktemp("creased")
    plate = _write_obj(root / "plate.obj", _box(PLATE))
    cyl = root / "cylinder.ply"
    c = trimesh.creation.cylinder(radius=CYL_R, height=CYL_L, sections=128)
    cyl.write_bytes(trimesh.exchange.ply.export_ply(c, vertex_normal=True))
    return {"plate": (plate, R_PLATE), "cyl": (cyl, R_CYL)}


@pytest.fixture(scope="module")
def blender_mattes(meshes, tmp_path_factory):
    """Both rendered in one Blender process; (mattes, what it printed on stderr)."""
    from matting_render.matte.decode import decode_folder
    from matting_render.matte.recipe import MatteRecipe
    from matting_render.render.jobs import MatteView, render_calibration

    root = tmp_path_factory.mktemp("frames")
    views = [MatteView(mesh_path=str(p), R=R.tolist(), t=T, K=K.tolist(), width=W, height=H,
                       out_dir=str(root / name), screen_depth=SCREEN, ior=IOR,
                       recipe=MatteRecipe(code_margin=MARGIN, rho_samples=64))
             for name, (p, R) in meshes.items()]
    err = pyio.StringIO()
    with contextlib.redirect_stderr(err):
        render_calibration(views)
    return {name: decode_folder(root / name) for name in meshes}, err.getvalue()


def _interior(mask):
    return cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


@pytest.mark.blender
def test_plate_without_normals_matches_exact_refraction(blender_mattes):
    """Was (trimesh's normals, a lens): median error 72 px, flow up to 161 px, 49 % of the interior valid."""
    matte = blender_mattes[0]["plate"]
    flow, valid, mask = _exact("plate")
    assert (matte.mask ^ mask).sum() <= 2
    inner = _interior(mask) & valid
    assert inner.sum() > 500
    assert matte.valid[inner].mean() >= 0.95
    assert abs(matte.valid[mask].mean() - valid[mask].mean()) <= 0.02      # total reflection at the sides alike
    err = np.linalg.norm(matte.flow - flow, axis=-1)[inner & matte.valid]
    assert np.median(err) <= 0.15 and np.percentile(err, 95) <= 0.25     # the quarter-pixel code's floor


@pytest.mark.blender
def test_cylinder_with_sharp_caps_matches_exact_refraction(blender_mattes, meshes):
    """Its file's normals are averaged over the rims: found (one warning naming the file) and split."""
    mattes, err = blender_mattes
    matte = mattes["cyl"]
    assert err.count("warning:") == 1 and f"{meshes['cyl'][0]}: 256 vertex normals are averaged" in err
    flow, valid, mask = _exact("cyl")
    assert (matte.mask ^ mask).sum() <= 3
    cap = _interior(_near_cap(R_CYL)) & mask
    side = _interior(mask) & ~_near_cap(R_CYL)
    for part in (cap, side):
        assert part.sum() > 150 and matte.valid[part & valid].mean() >= 0.95
    both = _interior(mask) & valid & matte.valid
    e = np.linalg.norm(matte.flow - flow, axis=-1)
    assert np.median(e[both & cap]) <= 0.15 and np.median(e[both & side]) <= 0.15
    assert np.percentile(e[both], 95) <= 0.3
    assert np.abs(flow[both & side]).max() > 50          # the side is a strong lens: agreement means something


@pytest.mark.mitsuba
@pytest.mark.parametrize("name", ["plate", "cyl"])
def test_mitsuba_traces_the_same_surface(meshes, name):
    from matting_render.crosscheck.mitsuba_render import trace_refraction

    path, R = meshes[name]
    flow, valid, mask = trace_refraction(path, R, T, K, W, H, SCREEN, IOR, margin_px=MARGIN, tir_reflects=False)
    fa, va, ma = _exact(name)
    assert (mask & ma).sum() / (mask | ma).sum() >= 0.995
    assert (valid == va)[_interior(ma)].mean() >= 0.99
    e = np.linalg.norm(flow - fa, axis=-1)[valid & va]
    assert np.median(e) <= 0.01 and np.percentile(e, 95) <= 0.1


@pytest.mark.blender
@pytest.mark.mitsuba
@pytest.mark.parametrize("name", ["plate", "cyl"])
def test_crosscheck_passes(blender_mattes, meshes, name):
    """crosscheck's comparison and thresholds (flow, mask, rho against its noise) on each Blender matte."""
    from matting_render.crosscheck.compare import DEFAULT_THRESHOLDS, compare_instance, threshold_failures
    from matting_render.crosscheck.mitsuba_render import render_rho, trace_refraction

    matte = blender_mattes[0][name]
    path, R = meshes[name]
    f, v, m = trace_refraction(path, R, T, K, W, H, SCREEN, IOR, margin_px=MARGIN, tir_reflects=False)
    rho = render_rho(path, R, T, K, W, H, SCREEN, IOR, spp=512, pixels=matte.mask | m, margin_px=MARGIN)
    metrics, _ = compare_instance(matte.flow, matte.valid, matte.mask, matte.rho, f, v, m, rho,
                                  rho_samples=(64, 512))
    assert threshold_failures(metrics, DEFAULT_THRESHOLDS) == [], metrics
    assert metrics["epe_p95"] <= 0.2 and metrics["valid_agreement"] >= 0.99


def test_weld_by_position_is_numpys_row_unique():
    """The 1-D sort that replaced np.unique(V, axis=0): the same indices, signed zeros and repeats included."""
    rng = np.random.default_rng(3)
    V = np.round(rng.normal(size=(500, 3)), 1)       # many repeated positions
    V[7] = V[11]
    V[20], V[21] = [0.0, 1.0, 2.0], [-0.0, 1.0, 2.0]
    expect = np.unique(V, axis=0, return_inverse=True)[1].reshape(-1)
    assert np.array_equal(normals.weld_by_position(V), expect)
    assert normals.weld_by_position(V)[20] == normals.weld_by_position(V)[21]
    assert normals.weld_by_position(np.zeros((0, 3))).shape == (0,)
