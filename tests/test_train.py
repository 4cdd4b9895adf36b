"""Ranger, schedule, config validation, and the overfit run (CLI -> checkpoint -> Predictor).

The overfit test takes its dataset from the `overfit_data` fixture: a tiny dataset rendered for real by
`matting-render render` (8 views of the mug stand-in, 128x96), or another one with REFLOW6D_OVERFIT_DATA=DIR (and
REFLOW6D_OVERFIT_OBJ=ID, default 1).
"""
import csv
import os

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from matting_render import io
from matting_render.errors import InputError
from matting_render.geometry import rotation_angle_deg as rotation_error_deg
from reflow6d.cli import main
from reflow6d.data import load_instances
from reflow6d.infer import Predictor
from reflow6d.ranger import Ranger
from reflow6d.train import apply_ablations, load_config, lr_factor, train

CONFIG = "configs/train/reflow6d.yaml"


def test_ranger_decreases_a_quadratic():
    torch.manual_seed(0)
    A = torch.randn(5, 5)
    A = A @ A.T + torch.eye(5)
    x = torch.nn.Parameter(torch.randn(5))
    opt = Ranger([x], lr=0.05)
    f = lambda: x @ A @ x  # noqa: E731
    start = float(f().detach())
    seen = []
    for i in range(600):
        opt.zero_grad()
        f().backward()
        opt.step()
        if i % 100 == 99:
            seen.append(float(f().detach()))
    assert all(b < a for a, b in zip(seen, seen[1:])) and seen[-1] < 1e-4 * start


def test_gradient_centralisation_ignores_the_per_row_mean_of_a_weight_gradient():
    w = torch.nn.Parameter(torch.zeros(3, 4))
    opt = Ranger([w], lr=0.1, k=100)
    w.grad = torch.tensor([[1.0], [2.0], [-1.0]]).expand(3, 4).clone()  # constant along each row
    opt.step()
    assert torch.equal(w.detach(), torch.zeros(3, 4))
    w.grad = torch.tensor([[1.0, -1.0, 0.0, 0.0]] * 3)  # zero-mean rows pass unchanged
    opt.step()
    assert w[0, 0] < 0 and w[0, 1] > 0 and w[0, 2] == 0


def test_lookahead_pulls_halfway_every_k_steps():
    x = torch.nn.Parameter(torch.zeros(4))  # 1-D: no centralisation
    opt = Ranger([x], lr=0.1, k=2, alpha=0.5)
    for _ in range(1):
        x.grad = torch.ones(4)
        opt.step()
    after1 = x.detach().clone()
    x.grad = torch.ones(4)
    opt.step()
    # step 2 (RAdam warm phase: momentum SGD) would reach after1 + d; Lookahead keeps half of it from 0
    m2 = 0.95 * 0.05 + 0.05
    fast2 = after1 - 0.1 * m2 / (1 - 0.95 ** 2)
    assert torch.allclose(x.detach(), 0.5 * fast2, atol=1e-6)


def test_schedule_warmup_flat_cosine():
    kw = dict(total=1000, warmup_iters=100, warmup_factor=0.001, anneal_point=0.72)
    assert lr_factor(0, **kw) == pytest.approx(0.001)
    assert lr_factor(50, **kw) == pytest.approx(0.5005)
    assert lr_factor(100, **kw) == 1.0 and lr_factor(719, **kw) == 1.0
    assert lr_factor(860, **kw) == pytest.approx(0.5)
    assert lr_factor(1000, **kw) == pytest.approx(0.0, abs=1e-12)


def test_config_rejects_unknown_keys_and_types(tmp_path):
    cfg = load_config(CONFIG)
    assert cfg.train.lr == 8e-4 and cfg.train.weight_decay == 0.01 and cfg.train.batch_size == 8
    assert cfg.data.input_res == 256 and cfg.data.min_visib == 0.3 and cfg.data.bbox_type == "amodal_clip"
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  backbone: resnet18\n  hed_channels: 12\n")
    with pytest.raises(InputError, match="model: unknown key 'hed_channels'"):
        load_config(bad)
    bad.write_text("optim:\n  lr: 1\n")
    with pytest.raises(InputError, match="unknown key 'optim'"):
        load_config(bad)
    with pytest.raises(InputError, match="train.batch_size: expected an integer"):
        load_config(CONFIG, ["train.batch_size=eight"])
    r = CliRunner().invoke(main, ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                                  "--config", str(bad)])
    assert r.exit_code == 2 and "unknown key 'optim'" in r.output
    assert not (tmp_path / "run").exists()
    r = CliRunner().invoke(main, ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                                  "--config", CONFIG, "--iterations", "-3"])
    assert r.exit_code == 2 and "--iterations -3: train.iterations: must be >= 0" in r.output
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def overfit_data(tmp_path_factory):
    """(dataset root, object id). Point REFLOW6D_OVERFIT_DATA at a rendered dataset to overfit on real mattes."""
    if os.environ.get("REFLOW6D_OVERFIT_DATA"):
        return os.environ["REFLOW6D_OVERFIT_DATA"], int(os.environ.get("REFLOW6D_OVERFIT_OBJ", "1"))
    import subprocess
    import sys

    import yaml

    tmp = tmp_path_factory.mktemp("overfit")
    data = yaml.safe_load(open("configs/datasets/demo.yaml").read())
    data["objects"] = ["mug_0"]   # the handle breaks the symmetry: every rotation error is meaningful
    data["camera"] = {"width": 128, "height": 96, "fx": 120.0, "fy": 120.0, "cx": 63.5, "cy": 47.5}
    data["splits"] = {"train_pbr": {"views": 8, "seed": 1}}
    data["render"].update(rgb_samples=8, rho_samples=32)
    (tmp / "mug.yaml").write_text(yaml.safe_dump(data))
    r = subprocess.run([sys.executable, "-m", "matting_render.cli", "render", "--config", str(tmp / "mug.yaml"),
                        "--out", str(tmp / "ds")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return str(tmp / "ds"), 1


def _mean_rotation_error(ckpt, root, obj, n=8):
    pred = Predictor.from_checkpoint(ckpt)
    errs, terrs = [], []
    for ins in load_instances(root, "train_pbr", [obj], 0.1)[:n]:
        rgb = io.read_image(ins.path("rgb"))
        r = pred.predict(rgb, ins.K, [tuple(ins.info["bbox_visib"])], [obj])[0]
        assert r["R"].shape == (3, 3) and r["t"].shape == (3,) and r["maps"]["flow"].shape[2] == 2
        errs.append(rotation_error_deg(r["R"], ins.R))
        terrs.append(np.linalg.norm(r["t"] - ins.t))
    return float(np.mean(errs)), float(np.mean(terrs)), pred


@pytest.mark.blender
@pytest.mark.slow
def test_overfit_drives_rotation_error_down(overfit_data, tmp_path):
    """8 rendered instances, 64 px crops, ResNet-18 with a 64-channel head, lr 1e-3, 600 iterations on the CPU."""
    root, obj = overfit_data
    torch.set_num_threads(2)
    run = tmp_path / "run"
    args = ["train", "--data", root, "--obj", str(obj), "--config", CONFIG, "--out", str(run), "--seed", "0",
            "--device", "cpu", "--set", "data.input_res=64", "--set", "model.head_channels=64",
            "--set", "data.augment=false", "--set", "data.cache=true", "--set", "data.n_model_points=500",
            "--set", "train.lr=1e-3", "--set", "train.warmup_iters=10", "--set", "train.log_every=5"]
    r = CliRunner().invoke(main, args + ["--iterations", "0"])
    assert r.exit_code == 0, r.output
    start, t_start, pred = _mean_rotation_error(run / "last.pt", root, obj)
    assert pred.iteration == 0 and pred.obj_ids == [obj]
    r = CliRunner().invoke(main, args + ["--iterations", "600", "--resume"])
    assert r.exit_code == 0, r.output
    end, t_end, pred = _mean_rotation_error(run / "last.pt", root, obj)
    print(f"overfit: mean rotation error {start:.1f} -> {end:.2f} deg, translation error {t_start:.1f} -> "
          f"{t_end:.1f} mm")
    assert pred.iteration == 600
    assert start > 30 and end < 1  # observed 0.08 deg on the 8 rendered mug views (GDRN head init: slow start)
    assert t_start > 200 and t_end < 30  # observed 567 -> 0.3 mm (objects at 450-550 mm)
    st = torch.load(run / "last.pt", weights_only=True)
    assert {"config", "obj_ids", "state_dict", "iteration"} <= set(st)
    # several boxes in one call give the same poses as one call per box (eval-mode batching)
    ins = load_instances(root, "train_pbr", [obj], 0.1)[:2]
    rgb = io.read_image(ins[0].path("rgb"))
    boxes = [tuple(ins[0].info["bbox_visib"]), tuple(ins[1].info["bbox_visib"])]
    both = pred.predict(rgb, ins[0].K, boxes, [obj, obj])
    one = pred.predict(rgb, ins[0].K, boxes[1:], [obj])[0]
    assert len(both) == 2 and np.allclose(both[1]["R"], one["R"], atol=1e-4)
    assert np.allclose(both[1]["t"], one["t"], rtol=1e-4)
    with pytest.raises(InputError, match="not in this checkpoint"):
        pred.predict(rgb, ins[0].K, boxes[:1], [obj + 7])
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert [int(x["iteration"]) for x in rows] == [1] + list(range(5, 601, 5))   # the first step shows the balance
    assert {"mask", "flow", "rho", "region", "rot", "centroid", "z", "composite", "total"} <= set(rows[0])
    assert cv2.imread(str(run / "curves.png")) is not None


@pytest.mark.parametrize("ablation, present, absent", [
    ("no_flow", {"rho"}, {"flow", "xyz", "composite"}),      # the composite needs both maps
    ("no_rho", {"flow"}, {"rho", "xyz", "composite"}),
    ("no_composite", {"flow", "rho"}, {"composite", "xyz"}),
    ("geometric", {"xyz", "region"}, {"flow", "rho", "composite"}),
])
@pytest.mark.blender
def test_ablation_switches_change_the_model_and_losses(overfit_data, tmp_path, ablation, present, absent):
    root, obj = overfit_data
    cfg = apply_ablations(load_config(CONFIG, ["data.input_res=64", "model.head_channels=32", "train.log_every=1",
                                               "train.batch_size=2", "data.n_model_points=100"]), [ablation])
    cfg.train.iterations, cfg.train.device = 1, "cpu"
    res = train(root, [str(obj)], cfg, tmp_path / "run", progress=False)
    assert present <= set(res["last"]) and not (absent & set(res["last"]))
    pred = Predictor.from_checkpoint(tmp_path / "run" / "last.pt")
    ins = load_instances(root, "train_pbr", [obj], 0.1)[0]
    out = pred.predict(io.read_image(ins.path("rgb")), ins.K,
                       [tuple(ins.info["bbox_visib"])], [obj])[0]
    assert np.isfinite(out["t"]).all() and abs(np.linalg.det(out["R"]) - 1) < 1e-4
    assert out["maps"]["mask"].shape == (16, 16) and out["maps"]["rho"].shape == (16, 16)


@pytest.mark.blender
def test_resume_continues_the_log_without_duplicates(overfit_data, tmp_path):
    root, obj = overfit_data
    cfg = load_config(CONFIG, ["data.input_res=64", "model.head_channels=32", "train.log_every=1",
                               "train.batch_size=2", "data.n_model_points=100", "train.ckpt_every=2"])
    cfg.train.iterations, cfg.train.device = 3, "cpu"
    run = tmp_path / "run"
    train(root, [str(obj)], cfg, run, progress=False)
    # pretend the run died after the checkpoint at iteration 2 but after logging iteration 3
    st = torch.load(run / "last.pt", weights_only=False)
    st["iteration"] = 2
    torch.save(st, run / "last.pt")
    cfg.train.iterations = 4
    res = train(root, [str(obj)], cfg, run, resume=True, progress=False)
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert res["iteration"] == 4 and [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]


def test_backbone_checkpoint_file_loads_by_name_and_bad_files_are_input_errors(tmp_path):
    from reflow6d.model import ModelConfig, ReFlow6D, ResNet

    torch.manual_seed(1)
    src = ResNet("resnet18")
    sd = dict(src.state_dict(), **{"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)})
    torch.save(sd, tmp_path / "resnet18.pth")  # what torchvision's resnet18 state dict looks like
    net = ReFlow6D(ModelConfig(backbone_ckpt=str(tmp_path / "resnet18.pth")), 64)
    assert torch.equal(net.backbone.layer4[1].conv2.weight, src.layer4[1].conv2.weight)
    torch.save({"something": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(InputError, match="no tensor of this checkpoint matches"):
        ReFlow6D(ModelConfig(backbone_ckpt=str(tmp_path / "other.pth")), 64)
    with pytest.raises(InputError, match="unknown backbone"):
        ReFlow6D(ModelConfig(backbone="vgg16"), 64)
    (tmp_path / "junk.pth").write_bytes(b"not a state dict")
    with pytest.raises(InputError, match="not a torch state-dict file"):
        ReFlow6D(ModelConfig(backbone_ckpt=str(tmp_path / "junk.pth")), 64)
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(tmp_path / "resnet18.safetensors"))
    net = ReFlow6D(ModelConfig(backbone_ckpt=str(tmp_path / "resnet18.safetensors")), 64)
    assert torch.equal(net.backbone.layer4[1].conv2.weight, src.layer4[1].conv2.weight)
    with pytest.raises(InputError, match="checkpoint not found"):
        Predictor.from_checkpoint(tmp_path / "missing.pt")


def test_per_object_mode_trains_one_model_per_object(tmp_path):
    """`--per-object`: one run folder per object, named after it, each checkpoint holding that object only."""
    from bop_fixture import write_fixture

    root = write_fixture(tmp_path / "ds", n_images=4, n_objects=2)
    args = ["train", "--data", str(root), "--config", CONFIG, "--out", str(tmp_path / "runs"), "--per-object",
            "--iterations", "2", "--device", "cpu", "--batch-size", "2", "--set", "data.input_res=64",
            "--set", "model.head_channels=32", "--set", "data.n_model_points=100"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    for oid, name in ((1, "wedge_0"), (2, "wedge_1")):
        st = torch.load(tmp_path / "runs" / name / "last.pt", weights_only=True)
        assert st["obj_ids"] == [oid] and st["iteration"] == 2
    assert r.output.count("loss terms, first -> last") == 2


def test_resume_refuses_a_damaged_checkpoint_or_other_objects(tmp_path):
    from bop_fixture import write_fixture

    root = write_fixture(tmp_path / "ds", n_images=4, n_objects=2)
    run = tmp_path / "run"
    args = ["train", "--data", str(root), "--config", CONFIG, "--out", str(run), "--iterations", "1", "--device",
            "cpu", "--batch-size", "2", "--set", "data.input_res=64", "--set", "model.head_channels=32",
            "--set", "data.n_model_points=100"]
    assert CliRunner().invoke(main, args + ["--obj", "1"]).exit_code == 0
    r = CliRunner().invoke(main, args + ["--obj", "2", "--resume"])
    assert r.exit_code == 2 and "was trained on objects [1]" in r.output and r.output.count("\n") == 1
    r = CliRunner().invoke(main, args + ["--obj", "1", "--resume", "--set", "model.head_channels=64"])
    assert r.exit_code == 2 and "its network differs" in r.output
    (run / "last.pt").write_bytes(b"not a checkpoint")
    r = CliRunner().invoke(main, args + ["--obj", "1", "--resume"])
    assert r.exit_code == 2 and "cannot read checkpoint to resume" in r.output and r.output.count("\n") == 1


def _same_run(a, b) -> list[list[dict]]:
    """Assert two run folders hold the same weights and logged the same losses, bit for bit; their log rows."""
    wa, wb = (torch.load(d / "last.pt", weights_only=True)["state_dict"] for d in (a, b))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    rows = [list(csv.DictReader(open(d / "log.csv"))) for d in (a, b)]
    assert [r["total"] for r in rows[0]] == [r["total"] for r in rows[1]]
    return rows


def test_a_killed_and_resumed_run_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    """Same weights and the same logged losses, bit for bit: the resumed run continues the epoch it was killed in
    with the same shuffling, jitter, colour and background draws (5 instances, batch 2: two batches an epoch, so
    the checkpoint at 3 falls mid-epoch)."""
    from bop_fixture import write_fixture

    import reflow6d.train as tr

    root = write_fixture(tmp_path / "ds", n_images=5)
    cfg = load_config(CONFIG, ["data.input_res=64", "model.head_channels=32", "train.log_every=1",
                               "train.batch_size=2", "data.n_model_points=100", "train.ckpt_every=3",
                               "train.warmup_iters=2"])
    cfg.train.iterations, cfg.train.device = 7, "cpu"
    train(root, ["1"], cfg, tmp_path / "whole", progress=False)

    real_step, calls = tr._step, []

    def dies_at_the_fifth_step(run, batch, iteration):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real_step(run, batch, iteration)

    monkeypatch.setattr(tr, "_step", dies_at_the_fifth_step)
    with pytest.raises(KeyboardInterrupt):
        train(root, ["1"], cfg, tmp_path / "killed", progress=False)
    monkeypatch.setattr(tr, "_step", real_step)
    assert torch.load(tmp_path / "killed" / "last.pt", weights_only=True)["iteration"] == 3
    train(root, ["1"], cfg, tmp_path / "killed", resume=True, progress=False)

    rows = _same_run(tmp_path / "whole", tmp_path / "killed")
    assert [r["iteration"] for r in rows[1]] == [str(i) for i in range(1, 8)]


def test_stop_at_then_resume_equals_the_uninterrupted_run_and_logs_gradient_shares(tmp_path):
    """--stop-at N ends at N of the same schedule; --resume continues it as if never stopped (weights and logged
    losses bit for bit). Gradient shares are logged at the first iteration and every grad_share_every, sum to
    1, and are 0 for the pose terms when Patch-PnP's input is detached (they reach the backbone only through
    the maps); a GT warm start of Patch-PnP trains too."""
    from bop_fixture import write_fixture

    root = write_fixture(tmp_path / "ds", n_images=5)
    sets = ["data.input_res=64", "model.head_channels=32", "train.log_every=2", "train.batch_size=2",
            "data.n_model_points=100", "train.warmup_iters=2", "train.grad_share_every=3", "train.pnp_gt_iters=2"]
    cfg = load_config(CONFIG, sets)
    cfg.train.iterations, cfg.train.device = 6, "cpu"
    train(root, ["1"], cfg, tmp_path / "whole", progress=False)
    # stopped at 3: the resumed sitting's first row (4) has no gradient shares, its next (6) has
    assert train(root, ["1"], cfg, tmp_path / "stopped", progress=False, stop_at=3)["iteration"] == 3
    assert torch.load(tmp_path / "stopped" / "last.pt", weights_only=True)["iteration"] == 3
    train(root, ["1"], cfg, tmp_path / "stopped", resume=True, progress=False)
    rows = _same_run(tmp_path / "whole", tmp_path / "stopped")
    assert [r["iteration"] for r in rows[1]] == ["1", "2", "3", "4", "6"]   # no row for the stop or the restart
    shares = {int(r["iteration"]): {k: float(v) for k, v in r.items() if k.startswith("gshare_") and v}
              for r in rows[0]}
    assert sorted(i for i, s in shares.items() if s) == [1, 3, 6]
    assert [{k: v for k, v in r.items() if k.startswith("gshare_")} for r in rows[1]] == [
        {k: v for k, v in r.items() if k.startswith("gshare_")} for r in rows[0]]   # the resumed run's too
    assert {"gshare_rot", "gshare_flow", "gshare_mask"} <= set(shares[1])
    assert all(abs(sum(s.values()) - 1) < 1e-6 for s in shares.values() if s)
    detached = load_config(CONFIG, sets + ["model.pnp_detach=true", "train.pnp_gt_iters=0"])
    detached.train.iterations, detached.train.device = 1, "cpu"
    train(root, ["1"], detached, tmp_path / "detached", progress=False)
    row = next(csv.DictReader(open(tmp_path / "detached" / "log.csv")))
    assert float(row["gshare_rot"]) == float(row["gshare_centroid"]) == float(row["gshare_z"]) == 0.0
    assert float(row["gshare_flow"]) > 0


def test_a_resume_on_another_thread_count_says_what_it_keeps(tmp_path):
    """last.pt records torch's intra-op thread count; a resume on another count (bit for bit needs the same one,
    docs/FORMATS.md "Resume") goes on and says so in one summary line; on the same count it says nothing."""
    from bop_fixture import write_fixture

    from reflow6d.train import run_summary

    root = write_fixture(tmp_path / "ds", n_images=4)
    cfg = load_config(CONFIG, ["data.input_res=64", "model.head_channels=32", "train.batch_size=2",
                               "data.n_model_points=100", "train.warmup_iters=1"])
    cfg.train.device = "cpu"
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        cfg.train.iterations = 1
        train(root, ["1"], cfg, tmp_path / "run", progress=False)
        assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["torch_threads"] == 1
        torch.set_num_threads(2)
        cfg.train.iterations = 2
        res = train(root, ["1"], cfg, tmp_path / "run", resume=True, progress=False)
        assert res["threads"] == (1, 2)
        assert any("resumed on 2 CPU threads, trained on 1" in ln for ln in run_summary(res, tmp_path / "run"))
        cfg.train.iterations = 3
        res = train(root, ["1"], cfg, tmp_path / "run", resume=True, progress=False)
        assert res["threads"] == (2, 2) and not any("threads" in ln for ln in run_summary(res, tmp_path / "run"))
    finally:
        torch.set_num_threads(threads)


def test_resume_refuses_a_checkpoint_trained_with_another_config(tmp_path):
    from bop_fixture import write_fixture

    root = write_fixture(tmp_path / "ds", n_images=4)

    def args(iterations, *more):
        return ["train", "--data", str(root), "--config", CONFIG, "--out", str(tmp_path / "run"), "--iterations",
                str(iterations), "--device", "cpu", "--batch-size", "2", "--set", "data.input_res=64", "--set",
                "model.head_channels=32", "--set", "data.n_model_points=100", *more]

    assert CliRunner().invoke(main, args(1)).exit_code == 0
    r = CliRunner().invoke(main, args(2, "--resume", "--set", "loss.no_composite=true"))
    assert r.exit_code == 2 and r.output.count("\n") == 1
    assert "was trained with loss.no_composite=False, this config has loss.no_composite=True" in r.output
    r = CliRunner().invoke(main, args(2, "--resume", "--set", "train.log_every=1"))   # longer, logged more often
    assert r.exit_code == 0, r.output


@pytest.mark.slow
def test_train_quiet_leaves_no_progress_redraws_and_keeps_the_summary(tmp_path):
    from bop_fixture import write_fixture

    root = write_fixture(tmp_path / "ds", n_images=2)
    args = ["train", "--data", str(root), "--config", CONFIG, "--iterations", "1", "--device", "cpu",
            "--batch-size", "2", "--set", "data.input_res=64", "--set", "model.head_channels=32",
            "--set", "data.n_model_points=100", "--obj", "wedge_0"]
    loud = CliRunner().invoke(main, args + ["--out", str(tmp_path / "a")])
    assert loud.exit_code == 0 and "\r" in loud.output, loud.output      # the bar, without --quiet
    quiet = CliRunner().invoke(main, args + ["--out", str(tmp_path / "b"), "--quiet"])
    assert quiet.exit_code == 0 and "\r" not in quiet.output, quiet.output
    assert [ln.split(" ", 1)[0] for ln in quiet.output.splitlines()] == ["loss", "wrote"]
