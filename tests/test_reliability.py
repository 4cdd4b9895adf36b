"""Bad and unusual inputs a new user tried (issue 12), through the real command lines: each ends with exit 2, one
stderr line `error: FILE-OR-KEY: problem`, no traceback, and no new file. Runs that fail halfway (a full disk)
leave nothing behind and finish with --resume once there is space.

Related refusals tested beside the code they guard: a damaged or other-objects `train --resume`
(test_train.py), `evaluate` on a dataset whose objects differ from the checkpoint's and `predict` with a box off
the image (test_evaluate.py), a damaged image record (test_dataset.py).
"""
import contextlib
import json
import os
import resource
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from bop_fixture import write_fixture
from click.testing import CliRunner

REPO = Path(__file__).resolve().parent.parent
CFG = REPO / "configs" / "datasets" / "demo.yaml"
SMALL_NET = ["--set", "data.input_res=64", "--set", "model.head_channels=32", "--set", "data.n_model_points=100",
             "--batch-size", "2", "--device", "cpu"]


def files_under(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")} if root.exists() else set()


def error_lines(stderr: str) -> list[str]:
    """stderr without progress-bar redraws."""
    return [ln for ln in stderr.replace("\r", "\n").splitlines() if ln.strip() and "%|" not in ln]


def assert_refused(code: int, stderr: str, *says: str) -> str:
    lines = error_lines(stderr)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), stderr[-3000:]
    for s in says:
        assert s in lines[0], lines[0]
    return lines[0]


def matting(*args, env=None, limit_file_bytes=None) -> subprocess.CompletedProcess:
    def limit():  # Python ignores SIGXFSZ, so an oversized write fails with EFBIG as a full disk fails with ENOSPC
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_file_bytes, limit_file_bytes))

    return subprocess.run([sys.executable, "-m", "matting_render.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, env=env, preexec_fn=limit if limit_file_bytes else None)


def invoke(main, *args):
    """Run a click command in this process; a warning would be one more stderr line for a user, so none may come."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        res = CliRunner().invoke(main, [str(a) for a in args])
    if res.exit_code:
        assert not seen, [str(w.message) for w in seen]
    return res.exit_code, res.stderr if res.exit_code else res.output


def demo_config(tmp_path: Path, **scene) -> Path:
    data = yaml.safe_load(CFG.read_text())
    data["scene"].update(scene)
    data["splits"] = {"train_pbr": {"views": 1, "seed": 1}}
    data["render"].update(rgb_samples=4, rho_samples=8)
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


# ------------------------------------------------------------------------------------------------- render
def test_impossible_scene_constraints_are_refused_before_anything_is_written(tmp_path):
    cfg = demo_config(tmp_path, objects_per_image=[40, 40])
    r = matting("render", "--config", cfg, "--out", tmp_path / "ds")
    assert_refused(r.returncode, r.stderr, str(cfg), "objects_per_image [40, 40]")
    assert not (tmp_path / "ds").exists()


def test_models_dir_files_named_like_the_objects_are_used_and_broken_ones_refused(tmp_path):
    from matting_render.dataset.models import procedural

    models = tmp_path / "cad"
    models.mkdir()
    bottle = procedural("bottle_0")[0]
    bottle.export(models / "bottle_0.ply")
    cfg = demo_config(tmp_path)
    r = matting("render", "--config", cfg, "--out", tmp_path / "ok", "--views", "0", "--models-dir", models)
    assert r.returncode == 0, r.stderr
    sources = {v["name"]: v["source"] for v in yaml.safe_load((tmp_path / "ok/models/objects.yaml").read_text())
               .values()}
    assert sources["bottle_0"] == str((models / "bottle_0.ply").resolve())
    assert sources["mug_0"].startswith("procedural:")   # no file named mug_0: its stand-in

    open_bottle = trimesh.Trimesh(bottle.vertices, bottle.faces[:-3])
    open_bottle.export(models / "bottle_0.ply")
    r = matting("render", "--config", cfg, "--out", tmp_path / "ds", "--models-dir", models)
    assert_refused(r.returncode, r.stderr, str(models / "bottle_0.ply"), "not watertight", "open edges")
    (models / "bottle_0.ply").unlink()
    (models / "mug_0.obj").write_text("v 0 0 0\nthis is not an OBJ file\n")
    r = matting("render", "--config", cfg, "--out", tmp_path / "ds", "--models-dir", models)
    assert_refused(r.returncode, r.stderr, str(models / "mug_0.obj"))
    (models / "mug_0.ply").write_text("ply\n")
    r = matting("render", "--config", cfg, "--out", tmp_path / "ds", "--models-dir", models)
    assert_refused(r.returncode, r.stderr, "several model files match", "mug_0.obj, mug_0.ply")
    assert not (tmp_path / "ds").exists()


def test_render_into_a_read_only_place_is_one_line(tmp_path):
    if os.geteuid() == 0:            # root ignores file modes: /proc refuses new entries to anyone
        out = Path("/proc/reflow6d_test/ds")
    else:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        out = ro / "ds"
    r = matting("render", "--config", demo_config(tmp_path), "--out", out)
    assert_refused(r.returncode, r.stderr, str(out.parent.parent) if os.geteuid() == 0 else str(out))
    assert not out.exists()


@contextlib.contextmanager
def small_disk(path: Path, size: str):
    """A tmpfs of `size` at `path` when this machine lets us mount one, else None (then a file-size limit)."""
    path.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                             capture_output=True).returncode == 0 if os.geteuid() == 0 else False
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", str(path)], check=True)


@pytest.mark.blender
def test_full_disk_is_one_line_leaves_nothing_and_resume_finishes(tmp_path):
    cfg = demo_config(tmp_path)
    with small_disk(tmp_path / "disk", "3m") as mounted:
        out = tmp_path / "disk" / "ds"
        r = matting("render", "--config", cfg, "--out", out, limit_file_bytes=None if mounted else 60_000)
        line = assert_refused(r.returncode, r.stderr, str(tmp_path / "disk"))
        assert ("No space left" in line or "no space left" in line) if mounted else "File too large" in line
        assert not out.exists()
        if mounted:
            subprocess.run(["mount", "-o", "remount,size=200m", str(tmp_path / "disk")], check=True)
        r = matting("render", "--config", cfg, "--out", out, "--resume")
        assert r.returncode == 0, r.stderr[-2000:]
        assert "rendered 1 images" in r.stdout
        assert json.loads((out / "train_pbr/000000/scene_gt.json").read_text())["0"]
        assert not (out / ".work").exists()


# ------------------------------------------------------------------------------------------------ decoder
def _frames(tmp_path: Path) -> Path:
    r = matting("patterns", "--width", 32, "--height", 24, "--out", tmp_path / "frames")
    assert r.returncode == 0, r.stderr
    return tmp_path / "frames"


MANIFEST_EDITS = [
    ("roi is a string", lambda m: m.update(roi="0,0,32,24"), "roi: expected [x0, y0, x1, y1]"),
    ("roi outside", lambda m: m.update(roi=[0, 0, 64, 24]), "roi: [0, 0, 64, 24] is not a non-empty box"),
    ("frame without file", lambda m: m["frames"][2].pop("file"), "frames[2]: lacks 'file'"),
    ("frames not a list", lambda m: m.update(frames={"file": "a.png"}), "frames: expected a non-empty list"),
    ("pattern axis", lambda m: m["frames"][0].update(patterns=[["z", 0, 0]]), "frames[0].patterns[0][0]"),
    ("width text", lambda m: m.update(width="32"), "width: expected an integer"),
    ("code not an object", lambda m: m.update(code="gray"), "code: expected an object"),
    ("no white", lambda m: m.pop("white"), "manifest lacks 'white'"),
]


@pytest.mark.parametrize("what, edit, says", MANIFEST_EDITS, ids=[e[0] for e in MANIFEST_EDITS])
def test_decoder_refuses_a_bad_manifest_naming_the_field(tmp_path, what, edit, says):
    frames = _frames(tmp_path)
    man = json.loads((frames / "manifest.json").read_text())
    edit(man)
    (frames / "manifest.json").write_text(json.dumps(man))
    r = matting("decode-graycode", frames, "--out", tmp_path / "out")
    assert_refused(r.returncode, r.stderr, str(frames / "manifest.json"), says)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------ train / evaluate
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A fixture dataset and a 1-iteration checkpoint trained on it through the CLI."""
    from reflow6d.cli import main

    tmp = tmp_path_factory.mktemp("trained")
    root = write_fixture(tmp / "ds", n_images=4)
    code, err = invoke(main, "train", "--data", root, "--out", tmp / "run", "--iterations", 1, *SMALL_NET)
    assert code == 0, err
    return root, tmp / "run" / "last.pt"


def test_train_on_a_split_without_flow_is_refused_before_the_first_iteration(trained, tmp_path):
    from reflow6d.cli import main

    root = shutil.copytree(trained[0], tmp_path / "ds")
    shutil.rmtree(root / "train_pbr" / "000000" / "flow")
    code, err = invoke(main, "train", "--data", root, "--out", tmp_path / "run", "--iterations", 1, *SMALL_NET)
    assert_refused(code, err, str(root / "train_pbr/000000/flow/000000_000000.exr"), "kinds: flow")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_resume_and_evaluate_refuse_a_damaged_checkpoint_in_one_line(trained, tmp_path, damage):
    from reflow6d.cli import main

    root, good = trained
    run = tmp_path / "run"
    run.mkdir()
    blob = good.read_bytes()
    (run / "last.pt").write_bytes(blob[: len(blob) // 2] if damage == "truncated" else b"\x80\x04not a pickle")
    before = files_under(tmp_path)
    code, err = invoke(main, "train", "--data", root, "--out", run, "--iterations", 2, "--resume", *SMALL_NET)
    assert_refused(code, err, str(run / "last.pt"), "cannot read checkpoint to resume")
    code, err = invoke(main, "evaluate", "--data", root, "--split", "train_pbr", "--checkpoint", run / "last.pt",
                       "--out", tmp_path / "eval")
    line = assert_refused(code, err, str(run / "last.pt"), "cannot read checkpoint")
    assert "weights_only" not in line
    assert files_under(tmp_path) == before


# ------------------------------------------------------------------------------------------ issue 27
def cli(pkg: str, *args, tmpdir: Path, limit_file_bytes=None) -> subprocess.CompletedProcess:
    """A command line of `pkg` (matting_render or reflow6d) in a fresh process whose $TMPDIR is `tmpdir`."""
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_file_bytes, limit_file_bytes))

    tmpdir.mkdir(exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmpdir), TQDM_DISABLE="1")
    return subprocess.run([sys.executable, "-m", f"{pkg}.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, preexec_fn=limit if limit_file_bytes else None)


def tree(*roots: Path) -> dict:
    """Every file under `roots` with its bytes' hash: a dataset untouched, nothing new beside a checkpoint."""
    import hashlib

    return {str(p): hashlib.md5(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for r in roots for p in sorted(Path(r).rglob("*"))}


def test_corrupt_asset_files_are_refused_before_rendering(tmp_path):
    """Issue 27 item 2: every texture, environment map, distractor mesh and background photo a config points at is
    opened before anything is rendered; a damaged one (Blender would show magenta, or nothing, and exit 0) is one
    line naming the file and its config key, and no dataset folder appears."""
    import cv2

    from matting_render.io import write_exr

    good = tmp_path / "good"
    for sub in ("tex", "hdri", "mesh", "bg"):
        (good / sub).mkdir(parents=True)
    cv2.imwrite(str(good / "tex" / "checker.png"), np.full((8, 8, 3), 128, np.uint8))
    cv2.imwrite(str(good / "hdri" / "flat.hdr"), np.full((8, 16, 3), 0.5, np.float32))
    trimesh.creation.box((20, 20, 20)).export(good / "mesh" / "box.ply")
    cv2.imwrite(str(good / "bg" / "photo.jpg"), np.full((32, 32, 3), 90, np.uint8))
    junk = np.random.default_rng(0).integers(0, 256, 200, np.uint8).tobytes()
    nan_map = np.full((4, 8), 0.5, np.float32)
    nan_map[1, 2] = np.nan
    cases = [("tex", "wood.png", junk, "scene.table_textures_dir: not a readable image"),
             ("hdri", "sky.hdr", junk, "scene.hdri_dir: not a readable image"),
             ("hdri", "nan.exr", None, "scene.hdri_dir: not a readable image"),
             ("mesh", "rock.ply", junk, "scene.distractors_dir: not a readable mesh"),
             ("bg", "street.jpg", junk, "render.backgrounds_dir: not a readable image")]
    tmp = tmp_path / "tmp"
    for n, (sub, name, payload, says) in enumerate(cases):
        assets = shutil.copytree(good, tmp_path / f"assets{n}")
        if payload is None:
            write_exr(assets / sub / name, {"R": nan_map, "G": nan_map, "B": nan_map})
        else:
            (assets / sub / name).write_bytes(payload)
        data = yaml.safe_load(CFG.read_text())
        data["splits"] = {"train_pbr": {"views": 1, "seed": 1}}
        data["scene"] = {"kind": "tabletop", "distance_mm": [450, 550], "elevation_deg": [30, 50],
                         "objects_per_image": [1, 1], "distractors": [1, 1], "screen_offset_mm": 100,
                         "drop_area_mm": 150, "table_textures_dir": str(assets / "tex"),
                         "hdri_dir": str(assets / "hdri"), "distractors_dir": str(assets / "mesh")}
        data["render"].update(backgrounds="dir", backgrounds_dir=str(assets / "bg"))
        cfg = tmp_path / f"cfg{n}.yaml"
        cfg.write_text(yaml.safe_dump(data))
        r = cli("matting_render", "render", "--config", cfg, "--out", tmp_path / f"ds{n}", tmpdir=tmp)
        assert_refused(r.returncode, r.stderr, str(assets / sub / name), says)
        assert not (tmp_path / f"ds{n}").exists() and not list(tmp.iterdir())


def edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_every_float_option_refuses_nan_and_infinity(trained, tmp_path):
    """Issue 27 item 1: one click type (cli.Finite) for every float option of both packages; configs' numbers
    (YAML, --set) go through validation.number, which refuses them too."""
    import click

    from matting_render.cli import COMMANDS as MR
    from matting_render.cli import Finite, LazyGroup
    from reflow6d.cli import COMMANDS as RF

    for lazy in (MR, RF):
        group = LazyGroup(lazy=lazy)
        for name in lazy:
            for p in group.get_command(None, name).params:
                if isinstance(p.type, click.types.FloatParamType):
                    assert isinstance(p.type, Finite), f"{name} {p.opts}: a float option that takes nan"
    root, ckpt = trained
    frames = _frames(tmp_path)
    before, tmp = tree(root, ckpt.parent, frames), tmp_path / "tmp"
    cases = [
        ("matting_render", ["annotate", root, "--split", "train_pbr", "--screen-offset-mm", "nan"],
         "--screen-offset-mm: expected a finite number, got 'nan'"),
        ("matting_render", ["annotate", root, "--split", "train_pbr", "--ior", "inf"], "--ior: expected a finite"),
        ("matting_render", ["decode-graycode", frames, "--out", tmp_path / "out", "--min-contrast", "nan"],
         "--min-contrast"),
        ("matting_render", ["render", "--config", CFG, "--out", tmp_path / "out", "--set", "scene.distance_mm=.inf"],
         "scene.distance_mm: expected a finite number"),
        ("reflow6d", ["evaluate", "--data", root, "--split", "train_pbr", "--checkpoint", ckpt, "--out",
                      tmp_path / "out", "--box-noise", "nan"], "--box-noise: expected a finite number"),
        ("reflow6d", ["predict", "--checkpoint", ckpt, "--image", root / "train_pbr/000000/rgb/000000.png",
                      "--camera", root / "camera.json", "--bbox", "nan,10,20,20", "--obj", "1", "--out",
                      tmp_path / "out"], "--bbox"),
        ("reflow6d", ["train", "--data", root, "--out", tmp_path / "out", "--set", "train.lr=.nan"],
         "train.lr: expected a finite number, got nan"),
    ]
    for pkg, args, says in cases:
        r = cli(pkg, *args, tmpdir=tmp)
        assert_refused(r.returncode, r.stderr, says)
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists() and not list(tmp.iterdir())
    assert tree(root, ckpt.parent, frames) == before


def test_inconsistent_dataset_files_are_refused_by_the_reader(trained, tmp_path):
    """Issue 27 item 3: bop.py checks cam_K (9 finite numbers, positive focal lengths), rotations, image and mask
    sizes, and models_info against the model files as it reads them, for every command (pack, annotate, train
    here)."""
    scene = "train_pbr/000000"
    edits = [
        ("scene_camera.json", lambda d: d["0"].update(cam_K=[220.0, 0.0, 63.5]), "cam_K must hold 9 numbers, got 3"),
        ("scene_camera.json", lambda d: d["1"]["cam_K"].__setitem__(0, 0.0) or d["1"]["cam_K"].__setitem__(4, 0.0),
         "image 1: focal lengths fx 0, fy 0 must be > 0"),
        ("scene_camera.json", lambda d: d["2"]["cam_K"].__setitem__(4, float("nan")), "non-finite number"),
        ("scene_gt.json", lambda d: d["3"][0].update(cam_R_m2c=[2, 0, 0, 0, 1, 0, 0, 0, 1]),
         "image 3 instance 0: cam_R_m2c is not a rotation"),
    ]
    tmp = tmp_path / "tmp"
    for k, (name, edit, says) in enumerate(edits):
        root = shutil.copytree(trained[0], tmp_path / f"ds{k}")
        edit_json(root / scene / name, edit)
        before = tree(root)
        for pkg, args in (("reflow6d", ["pack", root, "--out", tmp_path / "out/p.npz", "--test-split", ""]),
                          ("matting_render", ["annotate", root, "--split", "train_pbr"])):
            r = cli(pkg, *args, tmpdir=tmp)
            assert_refused(r.returncode, r.stderr, str(root / scene / name), says)
        assert tree(root) == before
    root = shutil.copytree(trained[0], tmp_path / "mask")     # a mask_visib/ of another size than the image
    from matting_render.io import write_png

    write_png(root / scene / "mask_visib/000002_000000.png", np.zeros((10, 10), np.uint8), rgb=False)
    before = tree(root)
    r = cli("reflow6d", "pack", root, "--out", tmp_path / "out/p.npz", "--test-split", "", tmpdir=tmp)
    assert_refused(r.returncode, r.stderr, str(root / scene / "mask_visib/000002_000000.png"),
                   "size 10x10 differs from the image's 128x96")
    assert tree(root) == before and not (tmp_path / "out").exists() and not list(tmp.iterdir())
    info_edits = [(lambda d: d["1"].update(diameter=d["1"]["diameter"] / 1000), "obj_id 1: diameter"),   # metres
                  (lambda d: d["1"].update(diameter=float("inf")), "obj_id 1: diameter holds a non-finite"),
                  (lambda d: d["1"].update(min_x=d["1"]["min_x"] + 10), "obj_id 1: min_x")]
    for k, (edit, says) in enumerate(info_edits):
        root = shutil.copytree(trained[0], tmp_path / f"info{k}")
        edit_json(root / "models/models_info.json", edit)
        before = tree(root)
        r = cli("reflow6d", "pack", root, "--out", tmp_path / "out/p.npz", "--test-split", "", tmpdir=tmp)
        assert_refused(r.returncode, r.stderr, str(root / "models/models_info.json"), says)
        assert tree(root) == before and not (tmp_path / "out").exists()


def test_evaluation_on_no_targets_is_refused_and_leaves_nothing(trained, tmp_path):
    """Issue 27 items 4 and 7: zero targets is one line (no 0.0 scores), before the network runs; no ONNX export
    beside the checkpoint, no output folder, nothing in $TMPDIR."""
    root = shutil.copytree(trained[0], tmp_path / "ds")
    (tmp_path / "ckpt").mkdir()
    ckpt = Path(shutil.copy(trained[1], tmp_path / "ckpt" / "last.pt"))
    edit_json(root / "train_pbr/000000/scene_gt_info.json",
              lambda d: [e.update(visib_fract=0.0) for im in d.values() for e in im])
    shutil.copytree(root / "train_pbr", root / "test")
    (root / "test_targets_bop19.json").write_text(json.dumps([{"im_id": 0, "inst_count": 1, "obj_id": 1,
                                                               "scene_id": 7}]))
    before, tmp = tree(root, tmp_path / "ckpt"), tmp_path / "tmp"
    for split, says in (("train_pbr", "no targets (GT instances with visib_fract >= 0.1): nothing to score"),
                        ("test", "no targets in the scenes of split test: nothing to score")):
        for runtime in ("onnx", "torch"):
            r = cli("reflow6d", "evaluate", "--data", root, "--split", split, "--checkpoint", ckpt, "--out",
                    tmp_path / "eval", "--runtime", runtime, "--device", "cpu", tmpdir=tmp)
            assert_refused(r.returncode, r.stderr, says)
    assert tree(root, tmp_path / "ckpt") == before
    assert not (tmp_path / "eval").exists() and not list(tmp.iterdir())


def test_remaining_tracebacks_are_one_line(trained, tmp_path):
    """Issue 27 item 6: predict with a singular or NaN K; pack and train onto a full disk (torch's and zipfile's
    writers hid the OSError); annotate with a NaN K names scene_camera.json."""
    root, ckpt = trained
    tmp, before = tmp_path / "tmp", tree(root, ckpt.parent)
    for k, (K, says) in enumerate([([0, 0, 63.5, 0, 0, 47.5, 0, 0, 1], "focal lengths fx 0, fy 0 must be > 0"),
                                   ([float("nan"), 0, 63.5, 0, 220, 47.5, 0, 0, 1], "non-finite number"),
                                   ([220, 0, 63.5, 0, 220, 47.5, 1, 0, 1], "not an intrinsic matrix")]):
        cam = tmp_path / f"K{k}.json"
        cam.write_text(json.dumps({"cam_K": K}))
        r = cli("reflow6d", "predict", "--checkpoint", ckpt, "--image", root / "train_pbr/000000/rgb/000000.png",
                "--camera", cam, "--bbox", "10,10,40,40", "--obj", "1", "--out", tmp_path / "pred", tmpdir=tmp)
        assert_refused(r.returncode, r.stderr, str(cam), says)
    with small_disk(tmp_path / "disk", "64k") as mounted:
        limit = None if mounted else 30_000
        for args, target in ((["pack", root, "--out", tmp_path / "disk/p.npz", "--test-split", ""], "p.npz"),
                             (["train", "--data", root, "--out", tmp_path / "disk/run", "--iterations", 1, *SMALL_NET],
                              "run/last.pt")):
            r = cli("reflow6d", *args, tmpdir=tmp, limit_file_bytes=limit)
            line = assert_refused(r.returncode, r.stderr, str(tmp_path / "disk" / target))
            assert ("No space left" in line) if mounted else ("File too large" in line), line
            assert "Traceback" not in r.stderr and not list((tmp_path / "disk").iterdir())
    nan_k = shutil.copytree(root, tmp_path / "nan_k")
    edit_json(nan_k / "train_pbr/000000/scene_camera.json", lambda d: d["0"]["cam_K"].__setitem__(0, float("nan")))
    r = cli("matting_render", "annotate", nan_k, "--split", "train_pbr", tmpdir=tmp)
    assert_refused(r.returncode, r.stderr, str(nan_k / "train_pbr/000000/scene_camera.json"), "image 0")
    assert not (tmp_path / "pred").exists() and not list(tmp.iterdir()) and tree(root, ckpt.parent) == before


def test_refused_or_killed_runs_leave_nothing_behind(trained, tmp_path):
    """Issue 27 item 7: a checkpoint save's temporary from a killed run is gone after --resume; a decode whose
    writing fails halfway removes what it wrote; predict leaves nothing in $TMPDIR (ONNX Runtime's .ses, torch's
    torchinductor_USER) and its ONNX export only once it predicts."""
    root, ckpt = trained
    run, tmp = shutil.copytree(ckpt.parent, tmp_path / "run"), tmp_path / "tmp"
    (run / ".last.abcd_123.pt").write_bytes(b"half a checkpoint")      # as a SIGKILL mid-save leaves it
    r = cli("reflow6d", "train", "--data", root, "--out", run, "--iterations", 2, "--resume", *SMALL_NET, tmpdir=tmp)
    assert r.returncode == 0, r.stderr
    assert not (run / ".last.abcd_123.pt").exists() and not [p for p in run.iterdir() if p.name.startswith(".")]
    frames = _frames(tmp_path)
    out = tmp_path / "decoded"
    (out / "flow.png").mkdir(parents=True)       # the previews cannot be written: after the EXRs
    r = cli("matting_render", "decode-graycode", frames, "--out", out, tmpdir=tmp)
    assert r.returncode == 2 and len(error_lines(r.stderr)) == 1, r.stderr
    assert files_under(out) == {"flow.png"}
    r = cli("reflow6d", "predict", "--checkpoint", run / "last.pt", "--image", root / "train_pbr/000000/rgb/000000.png",
            "--camera", root / "camera.json", "--bbox", "10,10,40,40", "--obj", "1", "--out", tmp_path / "pred",
            "--runtime", "onnx", tmpdir=tmp)
    assert r.returncode == 0, r.stderr
    assert len(list(run.glob("last.pt.*.onnx"))) == 1 and not list(tmp.iterdir())


@contextlib.contextmanager
def another_writer(folder: Path, sharded: bool):
    """A second process writing into `folder` (it holds the writer's claim, as a render or annotate does)."""
    code = ("import sys, time\nfrom matting_render.dataset.work import writer_claim\n"
            f"with writer_claim(sys.argv[1], sharded={sharded}):\n    print('held', flush=True)\n    time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield
    finally:
        proc.kill()
        proc.wait()


def test_two_writers_on_one_folder_and_another_config_are_refused(trained, tmp_path):
    """Issue 27 item 5: one writer per dataset unless sharded. While a render or annotate writes into a folder a
    second unsharded one (or a shard, while an unsharded one writes) is refused before writing; a folder that
    holds another config's dataset is refused with or without --resume, so two configs never mix."""
    from matting_render.config import load_config
    from matting_render.dataset.annotate import OUTPUTS
    from matting_render.dataset.writer import _check, _start

    cfg_path, tmp = demo_config(tmp_path), tmp_path / "tmp"
    out = tmp_path / "ds"
    out.mkdir()
    cfg = load_config(cfg_path)
    _start(cfg, out, _check(cfg, out), alone=True)      # a dataset's header files, as a first run writes them
    root = shutil.copytree(trained[0], tmp_path / "bop")
    for kind in OUTPUTS:                                # a plain BOP dataset, as annotate finds it
        for d in root.glob(f"train_pbr/*/{kind}"):
            shutil.rmtree(d)
    before = tree(out, root)
    with another_writer(out, sharded=False), another_writer(root, sharded=False):
        for shard in ("0/1", "1/2"):
            r = cli("matting_render", "render", "--config", cfg_path, "--out", out, "--shard", shard, tmpdir=tmp)
            assert_refused(r.returncode, r.stderr, str(out), "another run is writing into this dataset"
                           if shard == "0/1" else "an unsharded run is writing")
            r = cli("matting_render", "annotate", root, "--split", "train_pbr", "--shard", shard, "--resume",
                    tmpdir=tmp)
            assert_refused(r.returncode, r.stderr, str(root), "writing into this dataset")
    with another_writer(out, sharded=True):
        r = cli("matting_render", "render", "--config", cfg_path, "--out", out, tmpdir=tmp)
        assert_refused(r.returncode, r.stderr, "one writer per dataset unless sharded: --shard K/N")
    edited = yaml.safe_load(cfg_path.read_text())
    edited["render"]["rgb_samples"] = 8
    edited["splits"]["train_pbr"]["views"] = 0
    (tmp_path / "edited.yaml").write_text(yaml.safe_dump(edited))
    for resume in ([], ["--resume"]):
        r = cli("matting_render", "render", "--config", tmp_path / "edited.yaml", "--out", out, *resume, tmpdir=tmp)
        assert_refused(r.returncode, r.stderr, "edited.yaml", "holds a dataset rendered with another config")
    assert tree(out, root) == before and not list(tmp.iterdir())


def test_training_edge_cases_are_honest_or_refused(trained, tmp_path):
    """Issue 27 item 8: --iterations 0 writes the initial weights and says so (no log.csv claimed); a batch far
    beyond the data (more than stream.MAX_REPEATS times it) is one line and leaves no run folder."""
    root = trained[0]
    tmp = tmp_path / "tmp"
    r = cli("reflow6d", "train", "--data", root, "--out", tmp_path / "zero", "--iterations", 0, *SMALL_NET, tmpdir=tmp)
    assert r.returncode == 0, r.stderr
    assert "log.csv" not in r.stdout.splitlines()[-1] and "no iteration trained" in r.stdout
    assert (tmp_path / "zero/last.pt").is_file() and not (tmp_path / "zero/log.csv").exists()
    r = cli("reflow6d", "train", "--data", root, "--out", tmp_path / "big", "--iterations", 1, *SMALL_NET,
            "--batch-size", 1000, tmpdir=tmp)
    assert_refused(r.returncode, r.stderr, str(root), "train.batch_size 1000 is more than 4 times the 4 training")
    r = cli("reflow6d", "train", "--data", root, "--out", tmp_path / "neg", "--iterations", -1, *SMALL_NET, tmpdir=tmp)
    assert_refused(r.returncode, r.stderr, "train.iterations: must be >= 0")
    assert not (tmp_path / "big").exists() and not (tmp_path / "neg").exists() and not list(tmp.iterdir())
