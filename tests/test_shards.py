"""Sharding for SLURM arrays (--shard auto), the merge lock, and the start-up clean-up that must leave other
shards' writes in progress alone. No renders."""
import os
import subprocess
import sys
import threading
import time

import pytest

from matting_render import bop
from matting_render.commands import parse_shard
from matting_render.dataset import work
from matting_render.errors import InputError
from matting_render.io import atomic_target


@pytest.mark.parametrize("env, want", [
    ({"SLURM_ARRAY_TASK_ID": "0", "SLURM_ARRAY_TASK_MIN": "0", "SLURM_ARRAY_TASK_MAX": "2"}, (0, 3)),
    ({"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_MIN": "1", "SLURM_ARRAY_TASK_MAX": "3"}, (2, 3)),
    ({"SLURM_ARRAY_TASK_ID": "20", "SLURM_ARRAY_TASK_MIN": "0", "SLURM_ARRAY_TASK_STEP": "10",
      "SLURM_ARRAY_TASK_COUNT": "32"}, (2, 32)),
    ({"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_MIN": "5", "SLURM_ARRAY_TASK_COUNT": "4"}, (0, 4)),
])
def test_shard_auto_reads_the_array(env, want):
    assert parse_shard("auto", env) == want


@pytest.mark.parametrize("env", [
    {},                                                                                   # not an array task
    {"SLURM_ARRAY_TASK_ID": "7", "SLURM_ARRAY_TASK_MIN": "1", "SLURM_ARRAY_TASK_COUNT": "3"},   # a list 1,3,7
    {"SLURM_ARRAY_TASK_ID": "x", "SLURM_ARRAY_TASK_MIN": "0", "SLURM_ARRAY_TASK_MAX": "2"},
])
def test_shard_auto_refuses(env):
    with pytest.raises(InputError, match="--shard auto"):
        parse_shard("auto", env)


def test_shard_auto_outside_an_array_is_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    r = subprocess.run([sys.executable, "-m", "matting_render.cli", "render", "--config", "demo", "--out",
                        str(tmp_path / "d"), "--shard", "auto"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "--shard auto" in r.stderr, r.stderr


def test_clean_up_leaves_another_shards_write_in_progress(tmp_path):
    """Before the fix every hidden temporary went, so a shard starting while another wrote failed with 'No such
    file or directory'; now only stale ones (a killed run's) go."""
    folder = work.scene_dir(tmp_path, "train") / bop.MAP_DIRS[0]
    folder.mkdir(parents=True)
    stale = folder / ".000000_000000.abc.png"
    stale.write_bytes(b"old")
    os.utime(stale, (time.time() - 2 * work.STALE_TEMP_S,) * 2)
    with work.writer_claim(tmp_path, sharded=True) as first:   # the other shard, writing
        assert first
        with atomic_target(folder / "000001_000000.png") as tmp:
            tmp.write_bytes(b"half")
            with work.writer_claim(tmp_path, sharded=True) as alone:    # another shard starts now
                assert not alone
                work.clean_temp_files(tmp_path, ["train"], alone)
            with open(tmp, "ab") as f:
                f.write(b" and the rest")
    assert (folder / "000001_000000.png").read_bytes() == b"half and the rest"
    assert not stale.exists()


def test_one_writer_per_dataset_unless_sharded(tmp_path):
    """An unsharded run holds the folder alone: a second one, or a shard, is refused while it writes (FolderBusy,
    before anything is written); shards share it, and an unsharded run cannot start among them."""
    with work.writer_claim(tmp_path, sharded=False) as alone:
        assert alone
        for sharded in (False, True):
            with pytest.raises(work.FolderBusy, match="writing into this dataset"):
                with work.writer_claim(tmp_path, sharded=sharded):
                    pass
    with work.writer_claim(tmp_path, sharded=True), work.writer_claim(tmp_path, sharded=True) as second:
        assert not second
        with pytest.raises(work.FolderBusy, match="--shard K/N"):
            with work.writer_claim(tmp_path, sharded=False):
                pass
    with work.writer_claim(tmp_path, sharded=False) as alone:   # released when the runs end
        assert alone


def test_clean_up_alone_removes_a_killed_runs_temporaries(tmp_path):
    folder = work.scene_dir(tmp_path, "train") / ".parts"
    folder.mkdir(parents=True)
    (folder / ".000003.x1.json").write_text("{")          # just written, then the run was killed
    with work.writer_claim(tmp_path, sharded=False) as alone:
        work.clean_temp_files(tmp_path, ["train"], alone)
    assert not list(folder.iterdir())


def test_merge_lock_serialises(tmp_path):
    inside, overlap = [], []

    def merge():
        with work.scene_json_lock(tmp_path):
            if inside:
                overlap.append(1)
            inside.append(1)
            time.sleep(0.05)
            inside.pop()

    # filelock is per thread within one process (reentrant per object); separate objects exclude each other
    threads = [threading.Thread(target=merge) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not overlap
