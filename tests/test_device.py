"""`--device auto|cpu|cuda|optix` (matting_render/devices.py, bcommon.apply_device), Mitsuba's cuda_ad_rgb choice
(mitsuba_setup.select_variant) and bench/device_check.py's comparison. No GPU here: the GPU paths are tested up to
the point where a GPU would be needed (the refusal), with the device lists stubbed where the rule is pure."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from matting_render.crosscheck import mitsuba_setup
from matting_render.errors import InputError
from matting_render.matte.files import Matte
from matting_render.render import devices

REPO = Path(__file__).resolve().parent.parent
GPU = {"cuda": ["Fake RTX"], "optix": ["Fake RTX"]}
NO_GPU_HERE = pytest.mark.skipif(devices.nvidia_driver_present(), reason="this machine has an NVIDIA driver")


@pytest.fixture
def no_cache():
    devices.available_devices.cache_clear()
    yield
    devices.available_devices.cache_clear()


@pytest.mark.parametrize("requested,available,want", [
    ("cpu", {}, "cpu"), ("cpu", GPU, "cpu"),
    ("auto", {}, "cpu"), ("auto", {"cuda": [], "optix": []}, "cpu"), ("auto", {"cuda": ["A"]}, "cuda"),
    ("auto", {"optix": ["A"]}, "optix"), ("auto", GPU, "optix"),
    ("cuda", GPU, "cuda"), ("cuda", {"cuda": ["A"]}, "cuda"), ("optix", GPU, "optix"),
])
def test_resolve_device(requested, available, want):
    assert devices.resolve_device(requested, available) == want


@pytest.mark.parametrize("requested,available", [("cuda", {}), ("optix", {"cuda": ["A"]}), ("cuda", {"cuda": []}),
                                                 ("metal", GPU)])
def test_resolve_device_refuses_what_is_not_there(requested, available):
    with pytest.raises(InputError) as e:
        devices.resolve_device(requested, available, "no NVIDIA driver found")
    assert e.value.path == "--device" and requested in e.value.problem and "\n" not in e.value.problem


def test_every_device_has_settings():
    assert set(devices.DEVICE_SETTINGS) == set(devices.DEVICE_CHOICES) - {"auto"}
    assert devices.DEVICE_SETTINGS["cpu"].cycles_type == "NONE"
    assert {devices.DEVICE_SETTINGS[d].cycles_type for d in devices.GPU_DEVICES} == {"CUDA", "OPTIX"}


def test_choose_device_says_why(monkeypatch, capsys, no_cache):
    monkeypatch.setattr(devices, "nvidia_driver_present", lambda: False)
    assert devices.choose_device("auto") == "cpu"
    assert capsys.readouterr().out == "device: cpu (auto: no NVIDIA driver found (libcuda, /dev/nvidia*))\n"
    with pytest.raises(InputError, match="no NVIDIA driver found"):
        devices.choose_device("cuda")


def test_choose_device_probes_cycles_once(monkeypatch, capsys, no_cache):
    from matting_render.render import jobs as render

    calls = []
    monkeypatch.setattr(devices, "nvidia_driver_present", lambda: True)
    monkeypatch.setattr(render, "run_blender_script",
                        lambda script, job: calls.append(script) or {"cuda": ["Fake RTX"], "optix": [], "x": 1})
    assert devices.choose_device("auto") == "cuda"
    assert devices.choose_device("cuda") == "cuda"
    with pytest.raises(InputError, match=r"optix: no OptiX device on this machine \(Cycles lists CUDA: Fake RTX\)"):
        devices.choose_device("optix")
    assert calls == ["devices.py"]
    assert capsys.readouterr().out.splitlines() == ["device: cuda (auto: Fake RTX)", "device: cuda (--device cuda: "
                                                    "Fake RTX)"]


def test_a_failing_probe_means_the_cpu(monkeypatch, no_cache):
    from matting_render.render import jobs as render

    def crash(script, job):
        raise InputError("blender_scripts/devices.py", "Blender failed (exit -11): Segmentation fault")

    monkeypatch.setattr(devices, "nvidia_driver_present", lambda: True)
    monkeypatch.setattr(render, "run_blender_script", crash)
    assert devices.choose_device("auto") == "cpu"
    with pytest.raises(InputError, match="probe failed"):
        devices.choose_device("cuda")


@NO_GPU_HERE
@pytest.mark.parametrize("args", [
    ["render", "--config", "configs/datasets/demo.yaml", "--out", "{out}", "--views", "1", "--device", "cuda"],
    ["annotate", "{out}", "--split", "test", "--device", "optix"],
])
def test_cli_refuses_a_missing_gpu_in_one_line(tmp_path, args):
    out = tmp_path / "X"
    r = subprocess.run([sys.executable, "-m", "matting_render.cli", *(a.format(out=out) for a in args)],
                       capture_output=True, text=True, cwd=REPO)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: --device: "), r.stderr
    assert not out.exists()


def test_mitsuba_auto_without_cuda_keeps_the_cpu_rule(monkeypatch):
    def no_cuda(*a):
        raise AssertionError("auto tried CUDA without an NVIDIA driver")

    monkeypatch.setattr(mitsuba_setup, "nvidia_driver_present", lambda: False)
    monkeypatch.setattr(mitsuba_setup, "_try_cuda", no_cuda)
    want = "llvm_ad_rgb" if mitsuba_setup.find_libllvm() else "scalar_rgb"
    assert mitsuba_setup.select_variant("auto", "cpu") == want
    assert mitsuba_setup.select_variant("auto") == want
    for variant, device, flag in (("cuda_ad_rgb", "auto", "--variant"), ("cuda_ad_rgb", "cpu", "--variant"),
                                  ("llvm_ad_rgb", "cuda", "--variant"), ("auto", "cuda", "--device")):
        with pytest.raises(InputError) as e:
            mitsuba_setup.select_variant(variant, device)
        assert e.value.path == flag and "\n" not in e.value.problem


def test_mitsuba_auto_picks_cuda_when_it_loads(monkeypatch):
    import mitsuba as mi

    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)      # restored afterwards

    monkeypatch.setattr(mitsuba_setup, "nvidia_driver_present", lambda: True)
    monkeypatch.setattr(mitsuba_setup, "_try_cuda", lambda mi_, variant="cuda_ad_rgb": None)
    monkeypatch.setattr(mi, "variant", lambda: None)        # a fresh process
    assert mitsuba_setup.select_variant("auto") == "cuda_ad_rgb"
    assert mitsuba_setup.select_variant("auto", "optix") == "cuda_ad_rgb"


# ------------------------------------------------------------------------------------ bench/device_check.py
@pytest.fixture(scope="module")
def check():
    sys.path.insert(0, str(REPO / "bench"))
    import device_check
    return device_check


def _matte(seed=0, n=16, h=40, w=50):
    """A disc with a smooth flow, valid inside, rho the mean of n Bernoulli draws around 0.8."""
    yy, xx = np.mgrid[:h, :w]
    mask = (yy - h / 2) ** 2 + (xx - w / 2) ** 2 < 15 ** 2
    flow = np.where(mask[..., None], np.stack([xx * 0.25 - 3, yy * 0.25 + 1], -1), 0).astype(np.float32)
    rho = np.where(mask, np.random.default_rng(seed).binomial(n, 0.8, (h, w)) / n, 1.0).astype(np.float32)
    return Matte(flow, mask.copy(), rho, mask)


def test_device_check_passes_the_same_matte_and_sample_noise(check):
    a, noise = _matte(), _matte(seed=1)
    m = check.compare(a, _matte(), noise)
    assert m["flow_same_frac"] == 1.0 and m["flow_max_abs"] == 0 and m["mask_xor_px"] == 0 and m["rho_bias"] == 0
    assert m["rho_noise_mae"] > 0.05 and check.failures(m) == []
    assert check.failures(check.compare(a, _matte(seed=2), noise)) == []     # another draw of the same noise


def test_device_check_fails_other_flow_masks_and_rho(check):
    a, noise = _matte(), _matte(seed=1)
    b = _matte()
    ys, xs = np.nonzero(a.mask)
    b.flow[ys[:40], xs[:40]] += 0.25                                        # one texel off at 40 pixels
    m = check.compare(a, b, noise)
    assert m["flow_differ_px"] == 40 and abs(m["flow_max_abs"] - 0.25) < 1e-6
    assert any("flow the same" in f for f in check.failures(m))
    c = _matte()
    c.mask[ys[:10], xs[:10]] = False
    assert any("masks differ" in f for f in check.failures(check.compare(a, c, noise)))
    d = _matte(seed=2)
    d.rho[d.mask] *= 0.97                                                   # a bias of -0.024
    assert any("rho_bias" in f for f in check.failures(check.compare(a, d, noise)))
    e = _matte(seed=2, n=4)                                                 # twice the noise of 16 samples
    assert [f for f in check.failures(check.compare(a, e, noise)) if "rho_mae" in f]


# ------------------------------------------------------------------------------------------- inside Blender
@pytest.mark.blender
def test_cycles_probe_lists_devices():
    from matting_render.render.jobs import run_blender_script

    found = run_blender_script("devices.py", {})
    assert {"CUDA", "OPTIX"} <= set(found["compiled"])      # the pip wheel has the GPU back ends built in
    if not devices.nvidia_driver_present():
        assert found["cuda"] == found["optix"] == []


@NO_GPU_HERE
@pytest.mark.blender
def test_blender_refuses_a_missing_gpu_before_rendering(tmp_path):
    """What the CLI's check would let through (a stale probe, a job by hand) stops in bcommon.apply_device."""
    import trimesh

    from matting_render.render.jobs import MatteView, render_calibration

    trimesh.creation.icosphere(radius=20.0).export(tmp_path / "ball.ply")
    view = MatteView(mesh_path=str(tmp_path / "ball.ply"), R=np.eye(3).tolist(), t=[0.0, 0.0, 300.0],
                     K=[[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]], width=64, height=48,
                     out_dir=str(tmp_path / "view"), screen_depth=500.0)
    for device in ("cuda", "optix"):
        with pytest.raises(InputError) as e:
            render_calibration([view], device=device, work_dir=tmp_path / "jobs")
        assert e.value.path == "--device" and device in e.value.problem
    assert not (tmp_path / "view" / "manifest.json").exists()
