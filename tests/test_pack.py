"""`reflow6d pack`: the folder's batches from the file, training and evaluation from it on a machine without the
rendering stack (no bpy, Mitsuba, OpenEXR, trimesh, kornia, YAML, click, scipy, matplotlib), bad files in one line."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from bop_fixture import write_fixture

from reflow6d import data as D
from reflow6d import metrics as M
from reflow6d.config import Config
from reflow6d.model import IMAGENET_STD
from reflow6d.pack import PackedDataset, read_pack
from reflow6d.packer import write_pack
from reflow6d.stream import make_loader

REPO = Path(__file__).resolve().parent.parent
NORM = ((0.485, 0.456, 0.406), IMAGENET_STD)
BLOCKED = ("bpy", "mitsuba", "OpenEXR", "trimesh", "kornia", "yaml", "click", "scipy", "matplotlib")
MAPS = ("flow", "rho", "xyz")      # float16 in the pack


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = write_fixture(tmp_path_factory.mktemp("pack") / "ds", n_images=6, n_objects=2)
    return write_fixture(root, n_images=3, n_objects=2, split="test", seed=1)


def _config(input_res=128, **data) -> Config:
    cfg = Config()
    cfg.data = dataclasses.replace(cfg.data, input_res=input_res, **data)
    cfg.model = dataclasses.replace(cfg.model, head_channels=32)
    return cfg


@pytest.fixture(scope="module")
def packed(dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("packed") / "ds.npz"
    write_pack(dataset, _config(), path, progress=False)
    return path


def _pair(dataset, packed, **data):
    cfg = dataclasses.replace(_config().data, **data)
    return D.BOPMatteDataset(dataset, [1, 2], cfg, normalisation=NORM), PackedDataset(read_pack(packed), [1, 2], cfg,
                                                                                    NORM)


def _assert_same_sample(a: dict, b: dict, img_atol: float) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k in MAPS:   # float16 on disk: 2^-11 of the stored value (xyz: of mm, then normalised by the box)
            assert torch.allclose(a[k], b[k], rtol=2 ** -10, atol=1e-3), k
        elif k == "img":
            assert (a[k] - b[k]).abs().max() <= img_atol, k
        else:
            assert torch.equal(a[k], b[k]), k


def test_the_pack_gives_the_folder_batches(dataset, packed):
    folder, pack = _pair(dataset, packed, augment=False)
    assert len(folder) == len(pack) == 6
    for i in range(len(folder)):
        assert pack.record(i, {}).frame_scale == 1.0        # the fixture's crops enlarge: the image's own pixels
        torch.manual_seed(i)
        a = folder[i]
        torch.manual_seed(i)
        _assert_same_sample(a, pack[i], img_atol=0.0)        # PNG: the RGB is exact


def test_augmentations_run_on_the_window_as_on_the_image(dataset, packed):
    """Jitter, background replacement through the matte and the colour sequence: the same draws give the same
    sample (the window holds every crop the jitter can reach; the matte there is float16)."""
    folder, pack = _pair(dataset, packed, augment=True, bg_replace=1.0, color_jitter=1.0)
    for i in range(len(folder)):
        torch.manual_seed(10 + i)
        a = folder[i]
        torch.manual_seed(10 + i)
        b = pack[i]
        assert not np.allclose(a["center"].numpy(), D.box_center(pack.record(i, {}).bbox), atol=0.5)  # jittered
        _assert_same_sample({k: v for k, v in a.items() if k != "img"}, {k: v for k, v in b.items() if k != "img"},
                            0.0)
        assert (a["img"] - b["img"]).abs().mean() < 2e-3


def test_crops_that_shrink_the_image_come_from_a_resampled_window(dataset, tmp_path):
    """input_res 32 < the crop side: the window is stored on the crop's grid (RGB to 8 bits, maps nearest)."""
    path = tmp_path / "small.npz"
    write_pack(dataset, _config(32), path, progress=False)
    cfg = dataclasses.replace(_config(32).data, augment=False)
    folder = D.BOPMatteDataset(dataset, [1, 2], cfg, normalisation=NORM)
    pack = PackedDataset(read_pack(path), [1, 2], cfg, NORM)
    for i in range(len(folder)):
        assert pack.record(i, {}).frame_scale < 1
        a, b = folder[i], pack[i]
        assert ((a["img"] - b["img"]).abs().amax((1, 2)) <= 0.51 / 255 / torch.tensor(IMAGENET_STD) + 1e-6).all()
        agree = (a["mask"] == b["mask"]).float().mean()
        assert agree > 0.9, agree      # targets resampled twice (nearest of nearest): edges may move one pixel
        for k in ("R", "t", "K", "site", "center", "side", "coord"):
            assert torch.equal(a[k], b[k]), k


def test_size_of_the_demo_scale_pack(packed):
    # 6 windows + 3 test crops + two 10-vertex meshes; the demo dataset's numbers are in docs/MODEL.md
    assert packed.stat().st_size < 400_000


def test_loader_workers_draw_their_own_streams_reproducibly(packed, dataset):
    cfg = dataclasses.replace(_config().data, augment=True, bg_replace=0.0, color_jitter=0.0, num_workers=2)
    tc = dataclasses.replace(Config().train, batch_size=2, seed=0)
    runs = []
    for _ in range(2):
        ds = PackedDataset(read_pack(packed), [1, 2], cfg, NORM)
        ds.rng.random()                                     # a generator the main process already used
        torch.manual_seed(5)
        loader, _ = make_loader(ds, tc, 1, packed)
        assert loader.persistent_workers and loader.num_workers == 2
        runs.append(torch.cat([b["center"] for b in loader]))
    assert torch.equal(runs[0], runs[1])                     # the same seed, the same jitter
    assert len({tuple(c.tolist()) for c in runs[0]}) == len(runs[0])  # no two samples with one draw


def _learner(args, **kw):
    prelude = f"import sys\nfor m in {BLOCKED!r}:\n    sys.modules[m] = None\nfrom reflow6d.learner import main\n"
    code = prelude + f"rc = main({args!r})\nprint(sorted(m for m in {BLOCKED!r} if sys.modules.get(m)))\n" \
                     "sys.exit(rc)"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env, **kw)


@pytest.mark.slow
def test_train_and_evaluate_from_a_pack_without_the_rendering_stack(dataset, packed, tmp_path):
    run, ev = tmp_path / "run", tmp_path / "eval"
    r = _learner(["train", "--data", str(packed), "--out", str(run), "--set", "data.color_jitter=0.8"], timeout=300)
    assert r.returncode == 2 and r.stderr.strip() == (
        "error: data.color_jitter: 0.8: GDRNPP's colour sequence needs kornia, which does not import here; "
        "install it or set data.color_jitter=0")
    r = _learner(["train", "--data", str(packed), "--out", str(run), "--set", "train.iterations=3",
                  "--set", "data.color_jitter=0", "--set", "data.bg_replace=1",
                  "--set", "train.batch_size=2", "--set", "train.amp=bf16", "--set", "train.channels_last=false",
                  "--set", "train.log_every=1", "--set", "train.warmup_iters=1", "--device", "cpu"], timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (run / "last.pt").is_file() and (run / "log.csv").read_text().count("\n") == 4
    assert json.loads((run / "config.yaml").read_text())["train"]["amp"] == "bf16"   # JSON, a YAML subset
    r = _learner(["evaluate", "--data", str(packed), "--checkpoint", str(run / "last.pt"), "--out", str(ev)],
                 timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().endswith("[]")                   # none of them came in another way
    from reflow6d.evaluate import evaluate_checkpoint

    from_pack = json.loads((ev / "metrics.json").read_text())
    from_folder, _ = evaluate_checkpoint(dataset, "test", run / "last.pt", tmp_path / "ev_folder", runtime="torch",
                                         n_overlays=0, progress=False)
    for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "ADD(-S)", "n_targets", "re_deg", "te_mm"):
        assert from_pack[k] == pytest.approx(from_folder[k]), k


@pytest.mark.parametrize("damage", ["not_npz", "version", "missing"])
def test_bad_pack_files_are_one_line(packed, tmp_path, damage):
    bad = tmp_path / "bad.npz"
    if damage == "not_npz":
        bad.write_bytes(b"this is not a zip file")
    else:
        with np.load(packed) as z:
            arrays = {k: z[k] for k in z.files}
        if damage == "version":
            arrays["format"] = np.array("reflow6d-pack/0")
        else:
            del arrays["train_flow"]
        np.savez(bad, **arrays)
    r = _learner(["train", "--data", str(bad), "--out", str(tmp_path / "run")], timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert len(r.stderr.strip().splitlines()) == 1 and line.startswith(f"error: {bad}: ")
    expect = {"not_npz": "not a reflow6d pack", "version": "reflow6d-pack/0", "missing": "'train_flow'"}[damage]
    assert expect in line
    cli = subprocess.run([sys.executable, "-m", "reflow6d.cli", "evaluate", "--data", str(bad), "--checkpoint",
                          str(bad), "--out", str(tmp_path / "ev")], capture_output=True, text=True, cwd=REPO)
    assert cli.returncode == 2 and cli.stderr.strip().startswith(f"error: {bad}: ") and "Traceback" not in cli.stderr


def test_a_config_that_does_not_fit_the_pack_is_refused(packed):
    from matting_render.errors import InputError

    pack = read_pack(packed)
    with pytest.raises(InputError, match=r"data.input_res: packed with 128, config asks 256"):
        pack.check_config(_config(256))
    with pytest.raises(InputError, match=r"data.dzi_scale: .*needs at most 0.25"):
        pack.check_config(_config(dzi_scale=0.5))
    pack.check_config(_config(dzi_scale=0.1, dzi_shift=0.0))  # less jitter fits the windows


def test_scipy_free_twins_agree_with_the_originals():
    from scipy import spatial

    from matting_render.geometry import random_rotations, rotation_angle_deg
    from reflow6d.geometry import rotation_angle_deg as rotation_angle_deg_torch

    rng = np.random.default_rng(0)
    a, b = random_rotations(50, rng), random_rotations(50, rng)
    assert np.allclose(rotation_angle_deg_torch(a, b), rotation_angle_deg(a, b), atol=1e-9)
    pts, q = rng.normal(0, 50, (3000, 3)) + 400, rng.normal(0, 50, (500, 3)) + 400
    assert np.allclose(M.nearest_distances(q, pts), spatial.cKDTree(pts).query(q)[0], atol=1e-9)


@pytest.mark.slow
def test_gpu_learner_bench_smoke_run_without_the_rendering_stack(packed, tmp_path):
    """bench/gpu_learner.sh in smoke mode (the CPU stands in for the GPU) with the rendering stack unimportable."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(f"import sys\nfor m in {BLOCKED!r}:\n    sys.modules[m] = None\n")
    env = dict(os.environ, PYTHONPATH=str(site), PYTHON=sys.executable)
    r = subprocess.run(["bash", str(REPO / "bench" / "gpu_learner.sh"), str(packed), str(tmp_path / "out"),
                        "--smoke"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "out" / "gpu_learner.json").read_text())
    assert res["smoke"] and res["color_jitter"] == 0.0          # no kornia: the colour sequence is off
    assert set(res["it_per_s"]) == set(res["crop_ms"]) == {"none", "bf16"}
    assert all(v > 0 for v in [*res["it_per_s"].values(), *res["crop_ms"].values()])
    assert res["scores"]["none"]["AR"] is not None and res["input_res"] == 128
    assert "| train it/s float32 / bf16 |" in (tmp_path / "out" / "gpu_learner.md").read_text()


def test_pack_command_quiet_leaves_no_progress_redraws(dataset, tmp_path):
    from click.testing import CliRunner

    from reflow6d.cli import main

    base = ["pack", str(dataset), "--config", "configs/train/reflow6d.yaml", "--set", "data.input_res=64",
            "--obj", "wedge_0"]
    loud = CliRunner().invoke(main, base + ["--out", str(tmp_path / "a.npz")])
    assert loud.exit_code == 0 and "\r" in loud.output, loud.output      # the bar, without --quiet
    quiet = CliRunner().invoke(main, base + ["--out", str(tmp_path / "b.npz"), "--quiet"])
    assert quiet.exit_code == 0 and "\r" not in quiet.output and quiet.output.startswith("wrote "), quiet.output
