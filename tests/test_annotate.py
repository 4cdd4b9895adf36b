"""`matting-render annotate` (issue 16): mattes for the GT poses of an existing BOP dataset.

- A dataset rendered by `render`, stripped of its mattes and annotated again: flow, rho and xyz come back bit for
  bit, every other file is byte-identical, and a killed run's leftovers are replaced by --resume.
- A dataset in the BOP toolkit's layout written here (per-image intrinsics, two objects per image, a sphere PLY
  with vertex normals, an open mesh, no camera.json): the sphere's flow against the exact refraction, shards,
  --resume, --repair, the IoU report and --min-iou, then `reflow6d train` on it.
- Every refusal: exit 2, one stderr line naming the file, nothing written.
"""
import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml
from click.testing import CliRunner
from test_coco import check_coco_file
from test_reliability import SMALL_NET, assert_refused

from matting_render.cli import main
from matting_render.crosscheck.analytic import sphere_refraction
from matting_render.io import read_exr, read_flow_exr

REPO = Path(__file__).resolve().parent.parent
RADIUS = 40.0                 # mm, the sphere model
W, H = 160, 120
RENDER_ARGS = ["--screen-offset-mm", 100, "--code-margin", 32, "--rho-samples", 16]   # as tiny_render's config
MATTES = ("flow", "rho", "xyz")


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "matting_render.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"), **kw)


def md5s(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def tree(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


# ----------------------------------------------------------------------------------- render, then annotate
@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The demo config at 128x96: one object per image, no distractors; 2 + 1 views, 16 rho samples."""
    tmp = tmp_path_factory.mktemp("rendered")
    data = yaml.safe_load((REPO / "configs" / "datasets" / "demo.yaml").read_text())
    data["camera"] = {"width": 128, "height": 96, "fx": 120.0, "fy": 120.0, "cx": 63.5, "cy": 47.5}
    data["splits"] = {"train_pbr": {"views": 2, "seed": 1}, "test": {"views": 1, "seed": 2}}
    data["render"].update(rgb_samples=4, rho_samples=16)
    assert data["scene"]["screen_offset_mm"] == 100 and data["render"]["code_margin"] == 32   # RENDER_ARGS
    assert data["scene"]["objects_per_image"] == [1, 1] and data["scene"]["distractors"] == [0, 0]
    (tmp / "tiny.yaml").write_text(yaml.safe_dump(data))
    r = cli("render", "--config", tmp / "tiny.yaml", "--out", tmp / "ds", "--workers", 2)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / "ds"


@pytest.mark.blender
def test_annotating_a_rendered_dataset_gives_back_its_mattes_bit_for_bit(rendered, tmp_path):
    """With one object per image, render's screen (farthest body + offset) is annotate's (bounding sphere +
    offset) up to the float32 model file (< 1e-4 mm); flow is decoded texels, xyz the same position pass, rho the
    same seeded Cycles render: all three come back identical. Everything else is untouched."""
    ds = Path(shutil.copytree(rendered, tmp_path / "ds"))
    for split in ("train_pbr", "test"):
        for kind in MATTES:
            shutil.rmtree(ds / split / "000000" / kind)
        (ds / split / "000000" / "scene_rfa.json").unlink()
    before = md5s(ds)
    # what a run killed while writing image 0 of test leaves: its marker, a partial file, a temporary
    test_dir = ds / "test" / "000000"
    (test_dir / ".annotate" / "pending").mkdir(parents=True)
    (test_dir / ".annotate" / "pending" / "000000.json").write_text('{"gt_index": [0]}')
    (test_dir / "flow").mkdir()
    (test_dir / "flow" / "000000_000000.exr").write_bytes(b"half an EXR")
    (test_dir / "flow" / ".000000_000000.k1ll3d.exr").write_bytes(b"temporary")

    r = cli("annotate", ds, "--split", "train_pbr", *RENDER_ARGS, "--workers", 2)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "annotated 2 instances" in r.stdout and "wrote flow/, rho/, xyz/, mask_matte/" in r.stdout
    r = cli("annotate", ds, "--split", "test", *RENDER_ARGS)
    assert_refused(r.returncode, r.stderr, str(test_dir / "flow" / "000000_000000.exr"), "--resume")
    r = cli("annotate", ds, "--split", "test", *RENDER_ARGS, "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "annotated 1 instances" in r.stdout

    for split in ("train_pbr", "test"):
        d, ref = ds / split / "000000", rendered / split / "000000"
        for p in sorted((ref / "flow").glob("*.exr")):
            for kind in MATTES:
                got, want = read_exr(d / kind / p.name), read_exr(ref / kind / p.name)
                assert got.keys() == want.keys() and all(np.array_equal(got[c], want[c]) for c in got), (kind, p)
        ours, theirs = (json.loads((x / "scene_rfa.json").read_text()) for x in (d, ref))
        assert ours.keys() == theirs.keys()
        for im in ours:
            a, b = ours[im][0], theirs[im][0]
            assert abs(a["screen_depth_mm"] - b["screen_depth_mm"]) < 1e-4
            assert {k: a[k] for k in ("obj_id", "ior", "code", "valid_px")} == \
                   {k: b[k] for k in ("obj_id", "ior", "code", "valid_px")}
            rgb_only = ("rgb_samples", "denoise", "denoise_quality")    # annotate renders no RGB image
            assert a["renderer"] == {k: v for k, v in b["renderer"].items() if k not in rgb_only}
            assert a["annotate"] == {"model": f"models/obj_{a['obj_id']:06d}.ply", "repair": None,
                                     "screen": "bounding sphere + 100 mm"}
    after = md5s(ds)
    assert {f: after[f] for f in before} == before, "the dataset's files are untouched"
    new = sorted(set(after) - set(before))
    kinds = {f.split("/")[2] for f in new if f.count("/") == 3}
    assert kinds == {"flow", "rho", "xyz", "mask_matte", ".annotate"} and "annotate_report.json" in new
    assert len(new) == 1 + 2 + 3 * 5   # the report, 2 scene_rfa.json, per instance 4 files and a record
    assert not (ds / ".work").exists() and not (test_dir / ".annotate" / "pending").exists()
    rep = json.loads((ds / "annotate_report.json").read_text())
    assert rep["summary"]["instances"] == 3 and rep["summary"]["iou_min"] >= 0.99

    again = cli("annotate", ds, "--split", "test", *RENDER_ARGS, "--resume")
    assert again.returncode == 0 and "annotated 0 instances" in again.stdout, again.stderr[-2000:]
    assert md5s(ds) == after | {"annotate_report.json": md5s(ds)["annotate_report.json"]}


# ------------------------------------------------------------------------------- a dataset in BOP's layout
def sphere_model():
    """An icosphere (radius 40 mm) whose PLY carries exact radial vertex normals."""
    m = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    m.vertex_normals = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    return m


def wedge_model():
    from bop_fixture import make_mesh

    return make_mesh(0.8)


POSES = [   # per image: its K and (obj_id, R, t) of the sphere and the wedge
    ([[210.0, 0, 81.3], [0, 205.0, 57.9], [0, 0, 1]],
     [(1, (0.3, -0.2, 0.5), (-30.0, 5.0, 420.0)), (2, (1.0, 0.4, -0.3), (45.0, -10.0, 460.0))]),
    ([[180.0, 0, 77.6], [0, 190.0, 61.2], [0, 0, 1]],     # fy > fx (Blender's pixel aspect the other way)
     [(2, (-0.6, 0.9, 0.2), (-40.0, 12.0, 480.0)), (1, (0.0, 0.7, 1.1), (35.0, -6.0, 400.0))]),
]


def models_info(mesh) -> dict:
    from matting_render.dataset.models import diameter

    lo, hi = mesh.bounds
    return {"diameter": diameter(mesh.vertices), **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
            **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")}}


def write_bop_dataset(root: Path) -> Path:
    """models/ (a sphere with normals, an open wedge), models_info.json and split train/000003 with two images,
    as the BOP toolkit writes them; no camera.json (image size from the RGB). Masks come from a z-buffer of the
    closed shapes; the wedge's mask/ of image 1 is shifted by 5 px (a misaligned annotation)."""
    from scipy.spatial.transform import Rotation

    from matting_render.depth_render import render_depth

    def rotvec_to_matrix(rv):
        return Rotation.from_rotvec(rv).as_matrix()

    shapes = {1: sphere_model(), 2: wedge_model()}
    (root / "models").mkdir(parents=True)
    (root / "models" / "obj_000001.ply").write_bytes(
        trimesh.exchange.ply.export_ply(shapes[1], encoding="binary", vertex_normal=True))
    open_wedge = trimesh.Trimesh(shapes[2].vertices, shapes[2].faces[:-1], process=False)
    (root / "models" / "obj_000002.ply").write_bytes(trimesh.exchange.ply.export_ply(open_wedge))
    (root / "models" / "models_info.json").write_text(json.dumps({str(k): models_info(m) for k, m in shapes.items()}))
    scene = root / "train" / "000003"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    gt, cam, info = {}, {}, {}
    rng = np.random.default_rng(5)
    for im, (K, objs) in enumerate(POSES):
        depths = [render_depth(shapes[o], rotvec_to_matrix(rv), t, K, W, H) for o, rv, t in objs]
        near = np.min([np.where(d > 0, d, np.inf) for d in depths], axis=0)
        for k, ((o, _, _), d) in enumerate(zip(objs, depths)):
            mask, visib = d > 0, (d > 0) & (d <= near)
            if (im, o) == (1, 2):
                mask = np.roll(mask, 5, axis=1)
            cv2.imwrite(str(scene / "mask" / f"{im:06d}_{k:06d}.png"), mask.astype(np.uint8) * 255)
            cv2.imwrite(str(scene / "mask_visib" / f"{im:06d}_{k:06d}.png"), visib.astype(np.uint8) * 255)
            ys, xs = np.nonzero(visib)
            box = [int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1]
            info.setdefault(str(im), []).append({"bbox_obj": box, "bbox_visib": box, "px_count_all": int(mask.sum()),
                                                 "px_count_valid": int(visib.sum()),
                                                 "px_count_visib": int(visib.sum()),
                                                 "visib_fract": float(visib.sum() / (d > 0).sum())})
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        cv2.imwrite(str(scene / "depth" / f"{im:06d}.png"), np.where(np.isfinite(near), near * 10, 0).astype(np.uint16))
        gt[str(im)] = [{"cam_R_m2c": rotvec_to_matrix(rv).ravel().tolist(), "cam_t_m2c": list(t), "obj_id": o}
                       for o, rv, t in objs]
        cam[str(im)] = {"cam_K": np.ravel(K).tolist(), "depth_scale": 0.1}
    for name, data in (("scene_gt", gt), ("scene_camera", cam), ("scene_gt_info", info)):
        (scene / f"{name}.json").write_text(json.dumps(data, indent=2))
    return root


@pytest.fixture(scope="module")
def bop_source(tmp_path_factory):
    return write_bop_dataset(tmp_path_factory.mktemp("bop") / "ds")


@pytest.fixture(scope="module")
def annotated(bop_source, tmp_path_factory):
    """The BOP dataset annotated in two shards (--repair: the wedge is open), the second under --min-iou, then
    resumed; returns (dataset, the three runs, md5s before)."""
    ds = Path(shutil.copytree(bop_source, tmp_path_factory.mktemp("annotated") / "ds"))
    before = md5s(ds)
    runs = [cli("annotate", ds, "--split", "train", "--repair", "--shard", "0/2", "--rho-samples", 8),
            cli("annotate", ds, "--split", "train", "--repair", "--shard", "1/2", "--rho-samples", 8,
                "--min-iou", 0.9),
            cli("annotate", ds, "--split", "train", "--repair", "--rho-samples", 8, "--resume")]
    return ds, runs, before


@pytest.mark.blender
def test_bop_dataset_sphere_flow_matches_exact_refraction(annotated):
    """Each image's own K, the sphere's GT pose, the screen of its scene_rfa.json entry: the decoded flow against
    two exact Snell refractions through the sphere; its xyz lies on the sphere."""
    ds, runs, _ = annotated
    assert [r.returncode for r in runs] == [0, 1, 0], [r.stderr[-2000:] for r in runs]
    d = ds / "train" / "000003"
    rfa = json.loads((d / "scene_rfa.json").read_text())
    checked = 0
    for im, (K, objs) in enumerate(POSES):
        for k, (o, _, t) in enumerate(objs):
            if o != 1:
                continue
            e = rfa[str(im)][k]
            assert e["obj_id"] == 1 and e["screen_depth_mm"] == pytest.approx(t[2] + RADIUS + 150.0, abs=1e-3)
            flow, valid = read_flow_exr(d / "flow" / f"{im:06d}_{k:06d}.exr")
            want, want_valid, want_mask = sphere_refraction(K, W, H, t, RADIUS, 1.5, e["screen_depth_mm"])
            both = valid & want_valid
            assert both.sum() >= 0.85 * want_mask.sum()
            err = np.linalg.norm(flow - want, axis=-1)[both]
            assert np.median(err) <= 0.25 and np.percentile(err, 95) <= 1.0, (im, np.median(err))
            xyz = read_exr(d / "xyz" / f"{im:06d}_{k:06d}.exr")
            r = np.linalg.norm(np.stack([xyz[c] for c in "RGB"], -1), axis=-1)
            hit = cv2.imread(str(d / "mask_matte" / f"{im:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            assert np.abs(r[hit & (r > 0)] - RADIUS).max() < 0.05 and (r[~hit] == 0).all()
            checked += 1
    assert checked == 2


@pytest.mark.blender
def test_bop_dataset_shards_resume_repair_and_iou_report(annotated):
    ds, (first, second, resumed), before = annotated
    assert "annotated 2 instances" in first.stdout and "annotated 2 instances" in second.stdout
    assert "annotated 0 instances" in resumed.stdout
    for r in (first, second):
        assert "repaired obj_id 2: closed 3 open edges with 1 faces" in r.stdout
    lines = [ln for ln in second.stderr.splitlines() if ln.startswith("annotate:")]
    assert lines == ["annotate: 1 of 2 instances have a silhouette IoU below --min-iou 0.9 (worst: "
                     "train/000003/000001_000000)"]
    after = md5s(ds)
    assert {f: after[f] for f in before} == before, "models, masks, RGB and scene JSONs untouched"
    assert not (ds / ".work").exists()
    rep = json.loads((ds / "annotate_report.json").read_text())
    s = rep["summary"]
    assert s["instances"] == s["with_mask"] == 4 and s["worst"][0]["instance"] == "train/000003/000001_000000"
    assert s["iou_min"] < 0.9 < s["iou_median"] and s["iou_p5"] < 0.9
    assert sorted(r["iou"] for r in rep["instances"])[1] > 0.97      # the others agree with their masks
    assert "worst 4:" in resumed.stdout and "train/000003/000001_000000" in resumed.stdout
    rfa = json.loads((ds / "train" / "000003" / "scene_rfa.json").read_text())
    wedge = rfa["0"][1]
    assert wedge["annotate"]["repair"] == {"open_edges": 3, "faces_added": 1}
    assert wedge["annotate"]["model"] == "models/obj_000002.ply"
    assert check_coco_file(ds, ds / "train" / "000003") == 4


@pytest.mark.blender
@pytest.mark.slow
def test_reflow6d_trains_on_the_annotated_dataset(annotated, tmp_path):
    ds = annotated[0]
    r = subprocess.run([sys.executable, "-m", "reflow6d.cli", "train", "--data", str(ds), "--out",
                        str(tmp_path / "run"), "--iterations", "2", "--set", "data.split=train", *SMALL_NET],
                       capture_output=True, text=True, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "run" / "last.pt").is_file()


# ------------------------------------------------------------------------------------------------ refusals
def drop_model(ds):
    (ds / "models" / "obj_000001.ply").unlink()


def empty_split(ds):
    (ds / "val").mkdir()


def dataset_flow(ds):
    (ds / "train" / "000003" / "flow").mkdir()
    (ds / "train" / "000003" / "flow" / "000001_000000.exr").write_bytes(b"the dataset's own flow")


def dataset_rfa(ds):
    (ds / "train" / "000003" / "scene_rfa.json").write_text("{}")


REFUSALS = [   # (what, damage, extra args, file named, words)
    ("open mesh", None, [], "models/obj_000002.ply", ["not watertight (3 open edges)", "--repair"]),
    ("no model", drop_model, ["--repair"], "models/obj_000001.ply", ["no model for obj_id 1",
                                                                     "train/000003/scene_gt.json"]),
    ("no scene folders", empty_split, ["--split", "val"], "val", ["no scene folders"]),
    ("no split", None, ["--split", "test"], "test", ["split folder not found"]),
    ("screen in front", None, ["--repair", "--screen-depth-mm", 430], "train/000003/scene_gt.json",
     ["--screen-depth-mm 430 is not behind the object"]),
    ("dataset flow", dataset_flow, ["--repair"], "train/000003/flow/000001_000000.exr", ["exists", "--resume"]),
    ("dataset flow, resume", dataset_flow, ["--repair", "--resume"], "train/000003/flow/000001_000000.exr",
     ["not annotate's"]),
    ("dataset scene_rfa", dataset_rfa, ["--repair"], "train/000003/scene_rfa.json", ["not annotate's"]),
]


@pytest.mark.parametrize("what, damage, args, named, says", REFUSALS, ids=[r[0] for r in REFUSALS])
def test_refusals_are_one_line_and_write_nothing(bop_source, tmp_path, what, damage, args, named, says):
    ds = Path(shutil.copytree(bop_source, tmp_path / "ds"))
    if damage:
        damage(ds)
    split = [] if "--split" in args else ["--split", "train"]
    before, sums = tree(ds), md5s(ds)
    res = CliRunner().invoke(main, ["annotate", str(ds), *split, *map(str, args)])
    assert_refused(res.exit_code, res.stderr, str(ds / named), *says)
    assert tree(ds) == before and md5s(ds) == sums


@contextlib.contextmanager
def read_only_view(src: Path, at: Path):
    """`src` seen read-only at `at`: a read-only bind mount as root (who ignores file modes), else modes."""
    at.mkdir()
    if os.geteuid() != 0:
        shutil.rmtree(at)
        shutil.copytree(src, at)
        modes = {p: p.stat().st_mode for p in [at, *at.rglob("*")] if p.is_dir()}
        for p in modes:
            p.chmod(0o555)
        try:
            yield at
        finally:
            for p, m in modes.items():
                p.chmod(m)
        return
    if subprocess.run(["mount", "--bind", str(src), str(at)], capture_output=True).returncode != 0:
        pytest.skip("cannot bind-mount here")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(at)], check=True, capture_output=True)
        yield at
    finally:
        subprocess.run(["umount", str(at)], check=True)


def test_read_only_dataset_is_one_line(bop_source, tmp_path):
    sums = md5s(bop_source)
    with read_only_view(bop_source, tmp_path / "ro") as ro:
        res = CliRunner().invoke(main, ["annotate", str(ro), "--split", "train", "--repair"])
        assert_refused(res.exit_code, res.stderr, str(ro / ".work"), "Read-only file system"
                       if os.geteuid() == 0 else "Permission denied")
        assert not (ro / ".work").exists()
    assert md5s(bop_source) == sums


def test_screen_options_exclude_each_other(bop_source):
    res = CliRunner().invoke(main, ["annotate", str(bop_source), "--split", "train", "--screen-offset-mm", "50",
                                    "--screen-depth-mm", "900"])
    assert res.exit_code == 2 and "not both" in res.stderr
