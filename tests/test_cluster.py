"""The SLURM scale-out with a real SLURM (`make test-cluster`, not `make test`): a one-node cluster on localhost
(scripts/slurm/local_cluster.sh), render.sbatch as a 3-task array plus finalise.sbatch after it, compared file by
file (md5) with one unsharded render; train.sbatch with 2 CPU processes under torchrun. Skipped only where
local_cluster.sh says the daemons cannot run here (exit 77: not root, no packages); the daemons are stopped at
the end whatever happens."""
from __future__ import annotations

import hashlib
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytestmark = [pytest.mark.cluster, pytest.mark.blender, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
SLURM = REPO / "scripts" / "slurm"
VENV = Path(sys.executable).parent.parent      # the venv running the tests; the jobs use its console scripts
CANNOT_RUN = 77                                # local_cluster.sh: no daemons on this machine
ACTIVE = ("PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "SUSPENDED", "REQUEUED", "RESIZING")


def _free_port_pair() -> int:
    """A port P with P and P + 1 free (slurmctld, slurmd), so that another cluster on this machine is no clash."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", p + 1))
            return p
        except OSError:
            continue
    raise RuntimeError("no two consecutive free ports")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Environment for sbatch/squeue/scontrol against a freshly started local cluster; stopped afterwards."""
    state = tmp_path_factory.mktemp("slurm_state")
    env = dict(os.environ, SLURM_LOCAL_PORT=str(_free_port_pair()), VENV=str(VENV))
    script = [str(SLURM / "local_cluster.sh")]
    try:
        r = subprocess.run(script + ["start", str(state)], env=env, capture_output=True, text=True, timeout=900)
        if r.returncode == CANNOT_RUN:
            pytest.skip(r.stdout.strip() or "local_cluster.sh: the SLURM daemons cannot run here")
        assert r.returncode == 0, f"local_cluster.sh start failed:\n{r.stdout}{r.stderr}"
        env["SLURM_CONF"] = str(state / "slurm.conf")
        yield env
    finally:
        subprocess.run(script + ["stop", str(state)], env=env, capture_output=True, timeout=120)


def _slurm(env, *args) -> str:
    r = subprocess.run(list(args), env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"{' '.join(args)}: {r.stderr}"
    return r.stdout


def sbatch(env, *args) -> str:
    """Submit; returns the job id."""
    return _slurm(env, "sbatch", "--parsable", *args).strip().split(";")[0]


def wait(env, jobs: list[str], timeout: float) -> dict[str, tuple[str, str]]:
    """Wait until squeue lists none of `jobs` (an array: none of its tasks), then their final states from scontrol
    (the cluster keeps finished jobs for MinJobAge; there is no slurmdbd, so no sacct): {job or array task: (state,
    exit code)}. Past the timeout the jobs are cancelled and the test fails."""
    deadline = time.monotonic() + timeout
    while _slurm(env, "squeue", "-h", "-j", ",".join(jobs), "-o", "%i %T").strip():
        if time.monotonic() > deadline:
            subprocess.run(["scancel", *jobs], env=env, timeout=60)
            pytest.fail(f"jobs {jobs} still queued or running after {timeout:.0f} s")
        time.sleep(2)
    states = {}
    for job in jobs:
        for line in _slurm(env, "scontrol", "show", "job", "-o", job).splitlines():
            f = dict(kv.split("=", 1) for kv in line.split() if "=" in kv)
            task = f"{f['ArrayJobId']}_{f['ArrayTaskId']}" if f.get("ArrayTaskId") else f["JobId"]
            states[task] = (f["JobState"], f["ExitCode"])
    return states


def md5_tree(root: Path) -> dict[str, str]:
    """md5 of every file under root, hidden ones (.parts records) included."""
    return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _logs(folder: Path) -> str:
    return "\n".join(f"--- {p.name}:\n{p.read_text()[-3000:]}" for p in sorted(folder.glob("*.log")))


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> Path:
    """configs/datasets/demo.yaml at 80x60 with 6 images (4 train_pbr, 2 test) and few samples: seconds per image. Only
    keys demo.yaml has are changed, so it follows the stock config."""
    cfg = yaml.safe_load((REPO / "configs" / "datasets" / "demo.yaml").read_text())
    cfg["name"] = "cluster_tiny"
    cam = cfg["camera"]
    f = 80 / cam["width"]
    cfg["camera"] = {"width": 80, "height": 60, "fx": cam["fx"] * f, "fy": cam["fy"] * f, "cx": 39.5, "cy": 29.5}
    cfg["splits"] = {"train_pbr": {"views": 4, "seed": 1}, "test": {"views": 2, "seed": 2}}
    for key, value in {"rgb_samples": 4, "rho_samples": 64, "code_margin": 16}.items():
        if key in cfg["render"]:
            cfg["render"][key] = value
    path = tmp_path_factory.mktemp("cluster_config") / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def unsharded(tiny_config, tmp_path_factory) -> Path:
    """The reference: one `matting-render render` of the whole config, outside SLURM."""
    out = tmp_path_factory.mktemp("unsharded") / "ds"
    r = subprocess.run([str(VENV / "bin" / "matting-render"), "render", "--config", str(tiny_config), "--out",
                        str(out), "--workers", "1"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def test_render_array_and_finaliser_match_one_unsharded_render(cluster, tiny_config, unsharded, tmp_path):
    out, logs = tmp_path / "ds", tmp_path / "logs"
    logs.mkdir()
    common = ["--chdir", str(tmp_path), "--cpus-per-task", "1"]
    array = sbatch(cluster, *common, "--array=0-2", "-o", str(logs / "render_%a.log"), str(SLURM / "render.sbatch"),
                   str(tiny_config), str(out), "--workers", "1")
    final = sbatch(cluster, *common, f"--dependency=afterok:{array}", "-o", str(logs / "finalise.log"),
                   str(SLURM / "finalise.sbatch"), "render", str(tiny_config), str(out), "--workers", "1")
    states = wait(cluster, [array, final], timeout=600)
    expected = {f"{array}_{k}" for k in range(3)} | {final}
    assert set(states) == expected and all(s == ("COMPLETED", "0:0") for s in states.values()), \
        f"{states}\n{_logs(logs)}"
    shards = sorted(re.search(r"shard (\d+/\d+)", (logs / f"render_{k}.log").read_text())[1] for k in range(3))
    assert shards == ["0/3", "1/3", "2/3"]
    assert "finalise: complete" in (logs / "finalise.log").read_text(), _logs(logs)

    sharded, reference = md5_tree(out), md5_tree(unsharded)
    assert sorted(sharded) == sorted(reference), (set(sharded) ^ set(reference))
    differ = [p for p in reference if sharded[p] != reference[p]]
    assert not differ, f"{len(differ)} of {len(reference)} files differ from the unsharded render: {differ}"

    # the finaliser's check: an image without its record is a gap; it is rendered again (the same bytes), exit 3
    (out / "test" / "000000" / ".parts" / "000001.json").unlink()
    again = sbatch(cluster, *common, "-o", str(logs / "finalise_gap.log"), str(SLURM / "finalise.sbatch"),
                   "render", str(tiny_config), str(out), "--workers", "1")
    assert wait(cluster, [again], timeout=300) == {again: ("FAILED", "3:0")}, _logs(logs)
    assert "INCOMPLETE: the array left 1" in (logs / "finalise_gap.log").read_text()
    assert md5_tree(out) == reference


def test_train_sbatch_runs_two_cpu_ranks_under_torchrun(cluster, unsharded, tmp_path):
    run, ranks = tmp_path / "run", tmp_path / "ranks"
    env = dict(cluster, NPROC="2", TORCHRUN_OPTS=f"--log-dir {ranks} --tee 3")   # sbatch exports it all
    job = sbatch(env, "--chdir", str(tmp_path), "--cpus-per-task", "2", "-o", str(tmp_path / "train.log"),
                 str(SLURM / "train.sbatch"),
                 "--data", str(unsharded), "--config", str(REPO / "configs" / "train" / "reflow6d.yaml"),
                 "--out", str(run),
                 "--iterations", "2", "--device", "cpu", "--batch-size", "2", "--set", "data.input_res=64",
                 "--set", "model.head_channels=32", "--set", "data.n_model_points=100")
    states = wait(cluster, [job], timeout=300)
    log = (tmp_path / "train.log").read_text()
    assert states == {job: ("COMPLETED", "0:0")}, log[-3000:]
    assert "1 node(s) x 2 process(es), rendezvous localhost:" in log
    # torchrun's per-rank folders: two ranks ran (only rank 0 writes the run folder)
    assert sorted(p.name for p in ranks.glob("*/attempt_0/*")) == ["0", "1"], log[-3000:]
    assert (run / "last.pt").is_file() and "wrote " in log
