"""`reflow6d train` under torchrun: 2 CPU processes (gloo) on the small BOP fixture, through the real command line.
Each rank dumps what it drew and its parameters' checksum (REFLOW6D_DEBUG_DUMP, reflow6d.distributed)."""
import csv
import json
import os
import subprocess
import sys

import pytest
import torch

from reflow6d.distributed import DEBUG_DUMP_ENV

CONFIG = "configs/train/reflow6d.yaml"
N_INSTANCES, BATCH, ITERATIONS = 8, 2, 4     # 2 ranks x batch 2: two batches a rank an epoch, two epochs


def _torchrun(root, out, dump, *more):
    env = dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1", **{DEBUG_DUMP_ENV: str(dump)})
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "reflow6d.cli", "train", "--data", str(root), "--config", CONFIG, "--out", str(out),
           "--iterations", str(ITERATIONS), "--device", "cpu", "--batch-size", str(BATCH),
           "--set", "data.input_res=64", "--set", "model.head_channels=32", "--set", "data.n_model_points=100",
           "--set", "train.log_every=1", "--set", "train.warmup_iters=2", "--set", "train.ckpt_every=100", *more]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def _dump(folder, rank):
    recs = [json.loads(line) for line in open(folder / f"rank{rank}.jsonl")]
    return [r for r in recs if "iteration" in r], [r["params_sha256"] for r in recs if "params_sha256" in r]


def _params_sha256(path):
    from reflow6d.distributed import params_sha256
    from reflow6d.infer import Predictor

    return params_sha256(Predictor.from_checkpoint(path, runtime="torch").model)


@pytest.mark.slow
def test_two_ranks_share_the_epoch_average_the_log_and_resume_exactly(tmp_path):
    from bop_fixture import write_fixture

    root = write_fixture(tmp_path / "ds", n_images=N_INSTANCES)
    whole = tmp_path / "whole"
    r = _torchrun(root, whole, tmp_path / "dump_whole")
    assert r.stdout.count("wrote ") == 1 and "\r" not in r.stdout + r.stderr      # rank 0 alone reports
    assert sorted(p.name for p in whole.glob("*.pt")) == ["last.pt"]
    steps = [_dump(tmp_path / "dump_whole", k)[0] for k in (0, 1)]
    sums = [_dump(tmp_path / "dump_whole", k)[1] for k in (0, 1)]
    # disjoint shares that cover each epoch (iterations 1-2, 3-4)
    for first in (0, 2):
        seen = [sum((s["index"] for s in steps[k][first:first + 2]), []) for k in (0, 1)]
        assert not set(seen[0]) & set(seen[1]) and sorted(seen[0] + seen[1]) == list(range(N_INSTANCES))
    # the same parameters on both ranks, and in rank 0's checkpoint
    assert sums[0] == sums[1] == [_params_sha256(whole / "last.pt")]
    # the logged row is the mean of the ranks' own values
    rows = list(csv.DictReader(open(whole / "log.csv")))
    assert [int(r["iteration"]) for r in rows] == list(range(1, ITERATIONS + 1))
    for row, a, b in zip(rows, steps[0], steps[1]):
        assert a["terms"]["total"] != b["terms"]["total"]
        for key in ("total", "rot", "rot_err_deg"):
            assert float(row[key]) == (a["terms"][key] + b["terms"][key]) / 2

    # stopped mid-epoch at 3, then resumed under torchrun: the same weights, bit for bit
    stopped = tmp_path / "stopped"
    _torchrun(root, stopped, tmp_path / "dump_stopped", "--stop-at", "3")
    assert torch.load(stopped / "last.pt", weights_only=True)["iteration"] == 3
    _torchrun(root, stopped, tmp_path / "dump_resumed", "--resume")
    a = torch.load(whole / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(stopped / "last.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    resumed = [_dump(tmp_path / "dump_resumed", k)[0] for k in (0, 1)]
    assert [s["index"] for s in resumed[1]] == [s["index"] for s in steps[1][3:]]
    assert [r["total"] for r in csv.DictReader(open(stopped / "log.csv"))] == [r["total"] for r in rows]
