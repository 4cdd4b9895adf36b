"""Camera effects on the RGB only (matting_render/dataset/sensor.py): off by default, seeded per image, recorded,
and the ground truth of an image rendered with them is byte for byte the ground truth rendered without."""
import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from matting_render.config import RenderConfig, parse_render_section
from matting_render.dataset.sensor import SensorEffects, apply_effects, draw_effects
from matting_render.errors import InputError

REPO = Path(__file__).resolve().parent.parent
ON = {"exposure_ev": [0.5, 0.5], "white_balance": [0.1, 0.1], "blur_px": [1.0, 1.0], "noise": [0.02, 0.02],
      "jpeg_quality": [60, 60]}


def test_effects_are_off_by_default_seeded_and_do_what_they_say():
    render = RenderConfig()
    assert not draw_effects(render, 1, 0).active
    img = np.random.default_rng(0).integers(0, 256, (40, 50, 3), np.uint8)
    assert apply_effects(img, SensorEffects(), 0) is img
    on = parse_render_section("x.yaml", ON)
    fx = draw_effects(on, 1, 7)
    assert fx == draw_effects(on, 1, 7) and fx.jpeg_quality == 60 and fx.blur_px == 1.0
    assert all(0.9 <= g <= 1.1 for g in fx.white_balance) and len(set(fx.white_balance)) == 3
    flat = np.full((64, 64, 3), 100, np.uint8)
    noisy = apply_effects(flat, SensorEffects(noise=0.02), seed=3)
    assert abs(float(noisy.astype(float).std()) - 0.02 * 255) < 0.5
    assert np.array_equal(noisy, apply_effects(flat, SensorEffects(noise=0.02), seed=3))
    brighter = apply_effects(flat, SensorEffects(exposure_ev=1.0), 0)
    assert (brighter == 200).all()
    edge = np.zeros((32, 32, 3), np.uint8)
    edge[:, 16:] = 255
    blurred = apply_effects(edge, SensorEffects(blur_px=2.0), 0)
    assert 0 < blurred[0, 15, 0] < 255 and blurred[0, 0, 0] == 0
    assert not np.array_equal(apply_effects(img, SensorEffects(jpeg_quality=30), 0), img)
    for key, value, says in (("jpeg_quality", [50, 101], "max 101 > 100"), ("noise", [0.0, 2.0], "max 2.0 > 1"),
                             ("blur_px", [-1.0, 1.0], "blur_px"), ("noise", [float("nan"), 0.1], "noise")):
        with pytest.raises(InputError, match=says):
            parse_render_section("x.yaml", {key: value})


def md5s(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.md5(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and ".parts" not in p.parts}


@pytest.mark.blender
def test_effects_change_the_rgb_and_nothing_else(tmp_path):
    data = yaml.safe_load((REPO / "configs" / "datasets" / "demo.yaml").read_text())
    data["camera"] = {"width": 96, "height": 72, "fx": 100.0, "fy": 100.0, "cx": 47.5, "cy": 35.5}
    data["splits"] = {"train_pbr": {"views": 1, "seed": 4}}
    data["render"].update(rgb_samples=4, rho_samples=8)
    runs = {}
    for name, extra in (("plain", {}), ("camera", ON)):
        cfg = tmp_path / f"{name}.yaml"
        cfg.write_text(yaml.safe_dump(dict(data, render=dict(data["render"], **extra))))
        r = subprocess.run([sys.executable, "-m", "matting_render.cli", "render", "--config", str(cfg), "--out",
                            str(tmp_path / name), "--quiet"], capture_output=True, text=True, cwd=REPO)
        assert r.returncode == 0, r.stderr[-2000:]
        runs[name] = md5s(tmp_path / name)
    differ = sorted(k for k in runs["plain"] if runs["plain"][k] != runs["camera"][k])
    assert differ == ["render_config.json", "train_pbr/000000/rgb/000000.png", "train_pbr/000000/scene_camera.json"]
    cam = json.loads((tmp_path / "camera" / "train_pbr/000000/scene_camera.json").read_text())["0"]
    assert cam["rgb_effects"]["jpeg_quality"] == 60 and cam["rgb_effects"]["blur_px"] == 1.0
    assert "rgb_effects" not in json.loads((tmp_path / "plain" / "train_pbr/000000/scene_camera.json").read_text())["0"]
    assert dataclasses.asdict(SensorEffects()).keys() == cam["rgb_effects"].keys()
