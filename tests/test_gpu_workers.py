"""--workers N on a node with several GPUs: each Blender worker gets its own GPU (CUDA_VISIBLE_DEVICES, round
robin by worker slot), recorded in its result; on one GPU or the CPU the environment stays as it was. No GPU
here: the device list and Blender are stubs."""
import json
import subprocess
import threading
import time

import pytest

from matting_render.dataset import work
from matting_render.render import devices, jobs

RUN_BLENDER_SCRIPT = jobs.run_blender_script   # the real one: Blender itself is stubbed below (subprocess.run)


@pytest.mark.parametrize("device, available, env, want", [
    ("cuda", {"cuda": ["A", "B", "C"]}, {}, ["0", "1", "2"]),
    ("optix", {"optix": ["A", "B"]}, {"CUDA_VISIBLE_DEVICES": "4,6"}, ["4", "6"]),   # SLURM's own list
    ("cpu", {"cuda": ["A", "B"]}, {}, []),
])
def test_gpu_ids(device, available, env, want):
    assert devices.gpu_ids(device, available, env) == want


def test_one_gpu_or_none_changes_nothing(monkeypatch):
    monkeypatch.setattr(jobs, "_GPUS", [])
    jobs.share_gpus(["0"])
    assert jobs.worker_gpu("cuda") is None
    jobs.share_gpus(["0", "1"])
    assert jobs.worker_gpu("cpu") is None and jobs.worker_gpu("cuda") == "0"


@pytest.fixture
def fake_blender(monkeypatch):
    seen = []   # (thread, CUDA_VISIBLE_DEVICES or None)

    def run(cmd, env, **_):
        seen.append((threading.get_ident(), env.get("CUDA_VISIBLE_DEVICES")))
        job = json.loads(open(cmd[-1]).read())
        time.sleep(0.02)   # both workers busy at once
        open(job["result_path"], "w").write("{}")
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(jobs.subprocess, "run", run)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    return seen


@pytest.mark.parametrize("gpus", [["A", "B"], ["A"], []])
def test_each_worker_its_own_gpu(fake_blender, monkeypatch, gpus):
    monkeypatch.setattr(devices, "available_devices", lambda: ({"cuda": gpus}, "stub"))
    monkeypatch.setattr(jobs, "_GPUS", [])
    device = devices.choose_device("auto")          # what render and annotate call first
    assert device == ("cuda" if gpus else "cpu")
    results = []
    work.run_chunks(lambda c: results.append(RUN_BLENDER_SCRIPT("x.py", {}, device=device)),
                    [[i] for i in range(6)], workers=2, desc="t", unit="c", progress=False)
    per_thread = {}
    for thread, gpu in fake_blender:
        per_thread.setdefault(thread, set()).add(gpu)
    if len(gpus) > 1:
        assert all(len(v) == 1 for v in per_thread.values())            # a worker keeps its GPU
        assert sorted(g for v in per_thread.values() for g in v) == ["0", "1"][:len(per_thread)]
        assert sorted(r["gpu"] for r in results) == sorted(g for _, g in fake_blender)   # recorded
    else:
        assert all(g is None for _, g in fake_blender) and all("gpu" not in r for r in results)
