"""Training people can watch (reflow6d.watch): validation on a fixed held-out subset with the project's metrics,
best.pt, an EMA of the weights scored beside them and resumed with them, TensorBoard event files."""
import csv

import pytest
import torch
from bop_fixture import write_fixture

from matting_render.errors import InputError
from reflow6d.packer import write_pack
from reflow6d.train import load_config, train

CONFIG = "configs/train/reflow6d.yaml"
SETS = ["data.input_res=64", "model.head_channels=32", "train.log_every=1", "train.batch_size=2",
        "data.n_model_points=100", "train.warmup_iters=2", "data.color_jitter=0", "train.device=cpu"]


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    root = write_fixture(tmp_path_factory.mktemp("watch") / "ds", n_images=5)
    root = write_fixture(root, n_images=3, split="test", seed=1)
    path = root.parent / "ds.npz"
    write_pack(root, load_config(CONFIG, SETS), path, progress=False)
    return root, path


def _events(run_dir) -> set:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return set(acc.Tags()["scalars"]) | set(acc.Tags()["images"])


def test_validation_best_checkpoint_ema_and_tensorboard(packed, tmp_path):
    root, pack = packed
    cfg = load_config(CONFIG, SETS + ["train.iterations=4", "train.val_every=2", "train.val_targets=2",
                                      "train.ema=0.5", "train.grad_share_every=2"])
    train(pack, [], cfg, tmp_path / "run", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "val.csv")))
    assert [(r["iteration"], r["weights"]) for r in rows] == [("2", "raw"), ("2", "ema"), ("4", "raw"), ("4", "ema")]
    assert all(r["targets"] == "2" and 0.0 <= float(r["AR"]) <= 1.0 for r in rows)
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    assert float(best["validation"]["AR"]) == max(float(r["AR"]) for r in rows)
    assert "optimizer" not in best and best["iteration"] in (2, 4)
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    ema = last["ema_state_dict"]
    raw = last["state_dict"]
    key = "pnp.rot.weight"
    assert not torch.equal(ema[f"module.{key}"], raw[key])      # an average, not the weights
    tags = _events(tmp_path / "run")
    assert {"train/total", "train/lr", "train/rot_err_deg", "grad_share/rot", "val_raw/AR", "val_ema/AR",
            "maps/flow", "maps/mask"} <= tags


def test_a_resumed_run_continues_the_ema_and_the_validation_log(packed, tmp_path):
    _, pack = packed
    cfg = load_config(CONFIG, SETS + ["train.iterations=4", "train.val_every=2", "train.val_targets=2",
                                      "train.ema=0.5", "train.tensorboard=false"])
    train(pack, [], cfg, tmp_path / "whole", progress=False)
    train(pack, [], cfg, tmp_path / "parts", progress=False, stop_at=2)
    train(pack, [], cfg, tmp_path / "parts", resume=True, progress=False)
    a, b = (torch.load(tmp_path / r / "last.pt", weights_only=False) for r in ("whole", "parts"))
    assert all(torch.equal(a["ema_state_dict"][k], b["ema_state_dict"][k]) for k in a["ema_state_dict"])
    rows = [list(csv.DictReader(open(tmp_path / r / "val.csv"))) for r in ("whole", "parts")]
    assert rows[0] == rows[1]
    assert not list((tmp_path / "whole").glob("events.*"))


def test_validation_needs_a_pack(packed, tmp_path):
    root, _ = packed
    cfg = load_config(CONFIG, SETS + ["train.iterations=1", "train.val_every=1"])
    with pytest.raises(InputError, match="train.val_every: validation scores a pack's test crops"):
        train(root, [], cfg, tmp_path / "run", progress=False)
