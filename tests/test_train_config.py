"""The training config (reflow6d.config): every bad value is one InputError naming its source and key, `base:`
chains, `--set` overrides, old checkpoints' configs; and the PNG line plots (reflow6d.plots)."""
import dataclasses
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from matting_render import validation as V
from matting_render.errors import InputError
from reflow6d.config import (
    FIELDS,
    SECTIONS,
    Config,
    config_from_checkpoint,
    config_from_dict,
    load_config,
    read_config_file,
)
from reflow6d.plots import Series, line_plot, plot_training_log

CONFIGS = Path(__file__).resolve().parent.parent / "configs" / "train"
CONFIG = CONFIGS / "reflow6d.yaml"

# (override, the key its error must name)
BAD = [
    ("train.lr=-1", "train.lr"),
    ("train.lr=0", "train.lr"),
    ("data.bg_replace=5", "data.bg_replace"),
    ("data.color_jitter=-0.1", "data.color_jitter"),
    ("data.min_visib=1.5", "data.min_visib"),
    ("model.mode=bogus", "model.mode"),
    ("model.backbone=vgg16", "model.backbone"),
    ("data.input_res=100", "data.input_res"),
    ("data.input_res=0", "data.input_res"),
    ("model.head_channels=50", "model.head_channels"),
    ("train.device=gpu", "train.device"),
    ("train.batch_size=eight", "train.batch_size"),
    ("train.batch_size=2.5", "train.batch_size"),
    ("train.iterations=true", "train.iterations"),
    ("model.use_flow=1", "model.use_flow"),
    ("loss.rot=nan", "loss.rot"),
    ("data.split=[1]", "data.split"),
    ("model.hed_channels=12", "hed_channels"),
    ("data.n_regions=64", "n_regions"),          # declared once: model.n_regions
    ("optim.lr=1", "optim"),
    ("data.n_model_points=10", "data.n_model_points"),   # fewer points than model.n_regions
]


def _one_line(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def _write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("override, key", BAD)
def test_a_bad_set_value_names_the_flag_and_the_key(override, key):
    with pytest.raises(InputError) as e:
        load_config(CONFIG, [override])
    msg = _one_line(e)
    assert msg.startswith(f"--set {override}: ") and key in msg and str(CONFIG) not in msg


@pytest.mark.parametrize("override, key", BAD)
def test_a_bad_file_value_names_the_file_and_the_key(tmp_path, override, key):
    dotted, raw = override.split("=", 1)
    sec, name = dotted.split(".", 1)
    p = _write(tmp_path / "bad.yaml", {"base": str(CONFIG), sec: {name: yaml.safe_load(raw)}})
    with pytest.raises(InputError) as e:
        load_config(p)
    msg = _one_line(e)
    assert msg.startswith(f"{p.resolve()}: ") and key in msg


def test_messages_say_what_is_expected():
    cases = {"train.lr=-1": "train.lr: must be > 0.0, got -1.0",
             "data.bg_replace=5": "data.bg_replace: must be <= 1.0, got 5.0",
             "model.mode=bogus": "model.mode: expected one of refractive, geometric, got 'bogus'",
             "data.input_res=100": "data.input_res: must be a multiple of 32",
             "train.batch_size=eight": "train.batch_size: expected an integer, got 'eight'",
             "model.hed_channels=12": "model: unknown key 'hed_channels'"}
    for override, text in cases.items():
        with pytest.raises(InputError, match=text):
            load_config(CONFIG, [override])


def test_malformed_set_names_the_flag():
    for text in ("train.lr", "lr=1", "train.lr=[1"):
        with pytest.raises(InputError) as e:
            load_config(CONFIG, [text])
        assert _one_line(e).startswith(f"--set {text}: ")


def test_overrides_and_settings_apply_in_order():
    cfg = load_config(CONFIG, ["train.lr=1e-3", "data.input_res=64", "train.lr=2e-3"],
                      [("--seed 5", "train.seed", 5)])
    assert cfg.train.lr == 2e-3 and cfg.data.input_res == 64 and cfg.train.seed == 5
    with pytest.raises(InputError, match=r"^--device gpu: train.device"):
        load_config(CONFIG, (), [("--device gpu", "train.device", "gpu")])


def test_every_field_has_a_validator_and_the_defaults_pass():
    for name, cls in SECTIONS.items():
        assert set(FIELDS[name]) == {f.name for f in dataclasses.fields(cls)}, name
    assert config_from_dict({}) == Config()
    assert load_config(CONFIG) == Config()      # the shipped file spells out the defaults


def test_cross_field_loss_weights(tmp_path):
    zero = {k: 0.0 for k in ("mask", "region", "rot", "centroid", "z", "flow", "rho", "composite")}
    with pytest.raises(InputError, match="loss: every loss term of this model"):
        config_from_dict({"loss": zero})
    # the xyz weight counts for the geometric baseline only
    assert config_from_dict({"loss": zero, "model": {"mode": "geometric"}}).loss.xyz == 1.0
    with pytest.raises(InputError, match="loss: every loss term"):
        config_from_dict({"loss": dict(zero, xyz=0.0), "model": {"mode": "geometric"}})


def test_cpu_config_is_base_plus_its_changes():
    text = (CONFIGS / "reflow6d_cpu.yaml").read_text()
    assert "base: reflow6d.yaml" in text and "n_regions" not in text
    cpu, full = load_config(CONFIGS / "reflow6d_cpu.yaml"), load_config(CONFIG)
    changed = {(s, k) for s, sec in cpu.to_dict().items() for k, v in sec.items() if full.to_dict()[s][k] != v}
    assert changed == {("model", "head_channels"), ("data", "input_res"), ("train", "warmup_iters"),
                       ("train", "ckpt_every")}
    assert (cpu.model.head_channels, cpu.data.input_res, cpu.train.warmup_iters) == (128, 128, 100)
    d = cpu.to_dict()      # the resolved config (run folder, checkpoints) is the full dict
    assert "base" not in d and set(d["data"]) == {f.name for f in dataclasses.fields(SECTIONS["data"])}


def test_base_chain_merges_relative_to_the_including_file(tmp_path):
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "a.yaml", {"model": {"head_channels": 64}, "train": {"lr": 0.5, "seed": 3}})
    _write(tmp_path / "sub" / "b.yaml", {"base": "../a.yaml", "train": {"seed": 4}, "loss": None})
    _write(tmp_path / "c.yaml", {"base": "sub/b.yaml", "data": {"input_res": 64}, "model": None})
    d = read_config_file(tmp_path / "c.yaml")
    assert d == {"model": {"head_channels": 64}, "train": {"lr": 0.5, "seed": 4}, "loss": None,
                 "data": {"input_res": 64}}
    cfg = load_config(tmp_path / "c.yaml")
    assert (cfg.model.head_channels, cfg.train.lr, cfg.train.seed, cfg.data.input_res) == (64, 0.5, 4, 64)


def test_base_cycle_and_missing_base_are_refused(tmp_path):
    _write(tmp_path / "a.yaml", {"base": "b.yaml", "train": {"seed": 1}})
    _write(tmp_path / "b.yaml", {"base": "a.yaml"})
    with pytest.raises(InputError, match=r"base: cycle \(a.yaml -> b.yaml -> a.yaml\)") as e:
        load_config(tmp_path / "a.yaml")
    _one_line(e)
    _write(tmp_path / "self.yaml", {"base": "self.yaml"})
    with pytest.raises(InputError, match="base: cycle"):
        load_config(tmp_path / "self.yaml")
    _write(tmp_path / "m.yaml", {"base": "nothere.yaml"})
    with pytest.raises(InputError, match="base: .*nothere.yaml not found"):
        load_config(tmp_path / "m.yaml")
    _write(tmp_path / "n.yaml", {"base": 3})
    with pytest.raises(InputError, match="base: expected a file name"):
        load_config(tmp_path / "n.yaml")


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="config file not found"):
        load_config(tmp_path / "none.yaml")
    (tmp_path / "broken.yaml").write_text("train: [1\n")
    with pytest.raises(InputError, match="not valid YAML at line"):
        load_config(tmp_path / "broken.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(InputError, match="config must be a mapping of sections"):
        load_config(tmp_path / "list.yaml")
    _write(tmp_path / "sec.yaml", {"model": 3})
    with pytest.raises(InputError, match="model: expected a mapping"):
        load_config(tmp_path / "sec.yaml")


def test_old_checkpoint_configs_with_data_n_regions_still_load():
    old = Config().to_dict()
    old["data"]["n_regions"] = old["model"]["n_regions"]
    assert config_from_checkpoint(old, "last.pt") == Config()
    old["data"]["n_regions"] = 32
    with pytest.raises(InputError, match="data.n_regions: 32 differs from model.n_regions 64"):
        config_from_checkpoint(old, "last.pt")
    with pytest.raises(InputError, match="data.n_regions: unknown key: set model.n_regions"):
        config_from_dict(old)
    # a checkpoint is loaded for what it is: the training-only cross-field checks are not applied
    few = dict(Config().to_dict(), data=dict(Config().to_dict()["data"], n_model_points=10))
    assert config_from_checkpoint(few, "last.pt").data.n_model_points == 10


def test_dataset_takes_n_regions_from_the_model(tmp_path):
    from bop_fixture import write_fixture

    from reflow6d.config import DataConfig
    from reflow6d.data import BOPMatteDataset

    root = write_fixture(tmp_path / "ds", n_images=1, n_objects=1)
    ds = BOPMatteDataset(root, [1], DataConfig(input_res=64, augment=False, n_model_points=200), n_regions=8)
    assert ds.models[1].fps.shape == (8, 3) and int(ds[0]["regions"].max()) <= 8


def test_help_does_not_import_torch():
    code = ("import sys\nfrom click.testing import CliRunner\nfrom reflow6d.cli import main\n"
            "r = CliRunner().invoke(main, ['train', '--help'])\n"
            "assert r.exit_code == 0 and 'SECTION.KEY=VALUE' in r.output, r.output\n"
            "assert 'torch' not in sys.modules\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parent.parent)
    assert r.returncode == 0, r.stderr


def test_shared_validators():
    assert V.number("f", "k", 3, int, 0, 3) == 3
    with pytest.raises(InputError, match="^f: k: must be < 3, got 3"):
        V.number("f", "k", 3, int, 0, 3, hi_open=True)
    with pytest.raises(InputError, match="expected a finite number"):
        V.number("f", "k", float("inf"))
    with pytest.raises(InputError, match="expected an integer"):
        V.number("f", "k", True, int)
    assert V.number_range("f", "k", 2) == (2.0, 2.0)
    assert V.string("f", "k", None, none_as_empty=True) == ""
    with pytest.raises(InputError, match="expected a non-empty string"):
        V.string("f", "k", "", nonempty=True)
    with pytest.raises(InputError, match="^f: unknown key 'b' \\(known: a\\)"):
        V.check_keys("f", "", {"b": 1}, ["a"])


# ------------------------------------------------------------------------------------------------ plots
def _log_csv(path: Path, n: int = 40) -> Path:
    it = np.arange(1, n + 1)
    rows = ["iteration,lr,time_s,mask,flow,total,rot_err_deg"]
    rows += [f"{i},1e-4,{0.1 * i:.1f},{1 / i:.5f},{'' if i % 7 == 0 else f'{2 / i:.5f}'},{3 / i:.5f},"
             f"{90 * np.exp(-i / 10):.4f}" for i in it]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_training_log_plot_is_a_real_png(tmp_path):
    png = tmp_path / "run" / "curves.png"
    assert plot_training_log(_log_csv(tmp_path / "log.csv"), png)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50         # lines, text, antialiasing: not blank
    c0 = np.array([0xb4, 0x77, 0x1f])                                 # matplotlib's first colour (BGR)
    assert (np.abs(img.astype(int) - c0).sum(-1) < 30).sum() > 200   # the first series is drawn
    assert not list(png.parent.glob(".curves.*"))                     # no temporary file left beside it
    empty = tmp_path / "empty.csv"
    empty.write_text("iteration,lr,total\n")
    assert not plot_training_log(empty, tmp_path / "none.png") and not (tmp_path / "none.png").exists()


def test_line_plot_with_gaps_and_shared_colours(tmp_path):
    png = tmp_path / "curve.png"
    line_plot(png, [Series("a", [0, 10, 20], [10, None, 30], color=0, markers=True),
                    Series("a AR", [0, 10, 20], [5, 15, float("nan")], color=0, dashed=True)],
              ylabel="recall (%)", x_range=(0, None), y_range=(0, 100))
    img = cv2.imread(str(png))
    assert img is not None and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
