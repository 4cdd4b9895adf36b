"""Predictor's inference paths against the PyTorch eager network (the reference): runtime torch (inference_mode,
channels_last) and runtime onnx (the ONNX export run by ONNX Runtime, auto's choice on the CPU) give every output the
pose is decoded from within 1e-4 of eager, for any batch size, class-aware objects and the geometric baseline; the
export is cached beside the checkpoint and redone when the checkpoint changes; a missing onnxruntime is one error
line for --runtime onnx and PyTorch for auto. Correctness only: the timings are bench/infer_speed.py's."""
import copy
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from matting_render.errors import InputError
from reflow6d import infer
from reflow6d.config import Config, ModelConfig
from reflow6d.infer import OnnxNetwork, Predictor, resolve_runtime, torch_network
from reflow6d.model import ReFlow6D

REPO = Path(__file__).resolve().parent.parent
TOL = 1e-4      # max abs difference from eager that a runtime may have on any pose output
RES, MAP = 64, 16
SMALL = ["data.input_res=64", "model.head_channels=32"]
PATHS = ("torch", "onnx")


def _model(seed=0, n_objects=2, **kw) -> ReFlow6D:
    """A random network whose BatchNorms have non-trivial statistics (fresh ones fold to the identity)."""
    torch.manual_seed(seed)
    cfg = dataclasses.replace(ModelConfig(head_channels=32), **kw)
    model = ReFlow6D(cfg, RES, n_objects=n_objects, xyz_min=[[-40, -30, -20]] * n_objects,
                     xyz_size=[[80, 60, 40]] * n_objects)
    g = torch.Generator().manual_seed(seed + 1)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(0.2 * torch.randn(m.num_features, generator=g))
            m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.bias.data.copy_(0.2 * torch.randn(m.num_features, generator=g))
    return model.eval()


def _inputs(B=3, seed=2):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, 3, RES, RES, generator=g), torch.rand(B, 2, MAP, MAP, generator=g),
            torch.arange(B) % 2)


def _eager(model, *args) -> dict:
    with torch.no_grad():
        return model(*args)


def _runtime(name, model):
    return torch_network(model) if name == "torch" else OnnxNetwork(model, RES)


def _pose_keys(out):
    return [k for k in ("mask", "flow", "rho", "xyz", "rot6d", "site", "R_allo") if k in out]


@pytest.mark.parametrize("runtime", PATHS)
@pytest.mark.parametrize("mode", ["refractive", "geometric"])
def test_each_runtime_gives_the_eager_outputs_within_1e4(runtime, mode):
    model = _model(mode=mode)
    net = _runtime(runtime, model)
    for B in (1, 3):   # the export is traced at batch 2: the batch size stays free
        args = _inputs(B)
        ref, out = _eager(model, *args), net(*args)
        keys = _pose_keys(ref)
        assert {"mask", "rot6d", "site", "R_allo"} <= set(keys) and ("xyz" in keys) == (mode == "geometric")
        for k in keys:
            assert out[k].shape == ref[k].shape, k
            assert float((out[k] - ref[k]).abs().max()) <= TOL, (k, float((out[k] - ref[k]).abs().max()))
        assert float(ref["flow" if mode == "refractive" else "xyz"].std()) > 1e-3   # outputs that vary


def test_predict_gives_the_same_poses_and_maps_with_either_runtime():
    cfg = Config()
    cfg.model.head_channels, cfg.data.input_res = 32, RES
    model = _model()
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    boxes, objs = [(30.0, 20.0, 50.0, 40.0), (90.0, 50.0, 30.0, 45.0)], [1, 2]
    a, b = (Predictor(copy.deepcopy(model), cfg, [1, 2], runtime=r).predict(rgb, K, boxes, objs) for r in PATHS)
    for ra, rb in zip(a, b):
        assert np.abs(ra["R"] - rb["R"]).max() <= TOL
        assert np.abs(ra["t"] - rb["t"]).max() / 1000.0 <= TOL   # mm; the network's SITE depth is in metres
        for k in ("mask", "flow", "rho"):
            assert np.abs(ra["maps"][k] - rb["maps"][k]).max() <= TOL


def _save(path, seed=0):
    from reflow6d.checkpoint import save_checkpoint
    from reflow6d.train import load_config

    cfg = load_config(REPO / "configs" / "train" / "reflow6d.yaml", SMALL)
    torch.manual_seed(seed)
    save_checkpoint(path, ReFlow6D(cfg.model, cfg.data.input_res, n_objects=1), cfg, [1], 0)
    return path


def test_the_onnx_export_is_cached_beside_the_checkpoint_and_redone_when_it_changes(tmp_path):
    ckpt = _save(tmp_path / "m.pt")
    assert Predictor.from_checkpoint(ckpt, runtime="onnx") and not list(tmp_path.glob("*.onnx"))   # at first use
    assert Predictor.from_checkpoint(ckpt, runtime="onnx").network
    (first,) = tmp_path.glob("m.pt.*.onnx")
    stamp = first.stat().st_mtime_ns
    p = Predictor.from_checkpoint(ckpt, runtime="onnx")       # reused, not exported again
    assert p.network and first.stat().st_mtime_ns == stamp and p.runtime == "onnx"
    _save(ckpt, seed=1)                                        # retrained under the same name
    q = Predictor.from_checkpoint(ckpt, runtime="onnx")
    assert q.network
    (second,) = tmp_path.glob("m.pt.*.onnx")                   # the stale export is gone
    assert second != first and not list(tmp_path.glob(".*.tmp"))
    img, coord, idx = _inputs(2)
    idx = torch.zeros(2, dtype=torch.long)
    ref = Predictor.from_checkpoint(ckpt).network(img, coord, idx)
    out = q.network(img, coord, idx)
    assert all(float((out[k] - ref[k]).abs().max()) <= TOL for k in _pose_keys(ref))


def test_auto_is_onnx_on_the_cpu_and_torch_elsewhere_and_bad_choices_are_input_errors(monkeypatch):
    assert resolve_runtime("auto", "cpu") == "onnx" and resolve_runtime("auto", "cuda:0") == "torch"
    assert resolve_runtime("torch", "cpu") == "torch"
    with pytest.raises(InputError, match="unknown runtime 'tensorrt'"):
        resolve_runtime("tensorrt", "cpu")
    with pytest.raises(InputError, match="--runtime onnx: runs on the CPU only"):
        resolve_runtime("onnx", "cuda")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    assert resolve_runtime("auto", "cpu") == "torch"


def test_auto_runs_a_network_the_exporter_refuses_in_pytorch_with_a_warning(monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise RuntimeError("Unsupported operator\nmore lines")

    cfg = Config()
    cfg.model.head_channels, cfg.data.input_res = 32, RES
    monkeypatch.setattr(infer, "export_onnx", refuse)
    p = Predictor(_model(n_objects=1), cfg, [1])
    assert p.network and p.runtime == "torch"     # exported on first use
    assert "warning: ONNX export failed (RuntimeError: Unsupported operator); running" in capsys.readouterr().err
    with pytest.raises(RuntimeError, match="Unsupported operator"):
        assert Predictor(_model(n_objects=1), cfg, [1], runtime="onnx").network


def test_predict_without_onnxruntime_is_one_error_line(tmp_path, monkeypatch):
    from matting_render.io import write_png
    from reflow6d.cli import main

    ckpt = _save(tmp_path / "m.pt")
    write_png(tmp_path / "rgb.png", np.full((60, 80, 3), 120, np.uint8))
    (tmp_path / "K.json").write_text(json.dumps({"cam_K": [100.0, 0, 39.5, 0, 100.0, 29.5, 0, 0, 1]}))
    monkeypatch.setitem(sys.modules, "onnxruntime", None)      # import fails as if not installed
    args = ["predict", "--checkpoint", str(ckpt), "--image", str(tmp_path / "rgb.png"), "--camera",
            str(tmp_path / "K.json"), "--bbox", "20,15,30,25", "--out", str(tmp_path / "out")]
    res = CliRunner().invoke(main, args + ["--runtime", "onnx"])
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert lines[0].startswith("error: --runtime onnx: needs onnxruntime and onnx")
    assert not list(tmp_path.glob("*.onnx"))
    res = CliRunner().invoke(main, args)                        # auto: PyTorch
    assert res.exit_code == 0, res.output
