"""Work units of a dataset render: images as tasks in a fixed order, shards, chunks run on worker threads (one
Blender process each), per-image records (`.parts/IMID.json`, written last: the image is done), the folder lock
under which shards rebuild the scene JSONs, and the clean-up after a killed or failed run. `annotate` runs its own
units through the same chunks, workers and lock."""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import fcntl
import itertools
import json
import math
import os
import shutil
import time
from pathlib import Path

from .. import bop
from ..config import DatasetConfig
from ..errors import InputError
from ..render.jobs import set_worker

SCENE_ID = 0           # every rendered split is one scene folder


@dataclasses.dataclass(frozen=True)
class Task:
    split: str
    im_id: int


def scene_dir(out, split: str) -> Path:
    return bop.scene_path(out, split, SCENE_ID)


def part_path(out, task: Task) -> Path:
    return scene_dir(out, task.split) / ".parts" / f"{task.im_id:06d}.json"


def work_dir(out, task: Task) -> Path:
    return Path(out) / ".work" / f"{task.split}_{task.im_id:06d}"


def plan(cfg: DatasetConfig, shard: tuple[int, int] = (0, 1)) -> list[Task]:
    """All images of all splits, in a fixed order; shard (k, n) keeps every n-th starting at k."""
    tasks = [Task(s, i) for s, sc in cfg.splits.items() for i in range(sc.views)]
    k, n = shard
    return tasks[k::n]


def read_records(out, split: str) -> dict[int, dict]:
    parts = scene_dir(out, split) / ".parts"
    recs = {}
    for p in sorted(parts.glob("[0-9]*.json")) if parts.is_dir() else []:
        try:   # records are written atomically: an unreadable one is damage, not a killed run
            r = json.loads(p.read_text())
            recs[int(r["im_id"])] = r
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise InputError(p, "damaged image record; delete it and rerun with --resume to render that image "
                                "again") from None
    return recs


# A temporary untouched this long belongs to a killed run; younger ones may be another shard's write in progress.
STALE_TEMP_S = 3600.0
LOCK_TIMEOUT_S = 600.0


@contextlib.contextmanager
def scene_json_lock(out):
    """Exclusive lock on `OUT/.lock` (filelock). Shards that finish together take turns rebuilding the scene
    JSONs, so the last to write has read every record written before it. filelock's FileLock uses flock, which
    NFS (v4, or v3 with lockd) and Lustre (mounted with -o flock) honour across nodes; where the file system
    refuses flock (OSError), a SoftFileLock (O_EXCL create, atomic on NFS too) takes its place."""
    import filelock

    path = str(Path(out) / ".lock")
    try:
        lock = filelock.FileLock(path, timeout=LOCK_TIMEOUT_S)
        lock.acquire()
    except filelock.Timeout:
        raise InputError(path, f"another run held this lock for {LOCK_TIMEOUT_S:.0f} s") from None
    except OSError:   # no flock on this file system
        lock = filelock.SoftFileLock(path + ".soft", timeout=LOCK_TIMEOUT_S)
        try:
            lock.acquire()
        except filelock.Timeout:
            raise InputError(path + ".soft", "held by another run (or left by a killed one: delete it)") from None
    try:
        yield
    finally:
        lock.release()


class FolderBusy(InputError):
    """Another run is writing into the dataset folder in a way this one may not join (nothing was written)."""


@contextlib.contextmanager
def writer_claim(out, sharded: bool):
    """Hold a flock on the dataset folder while this run writes into it; yields whether the run is alone there.
    An unsharded run must be the only writer and holds the folder exclusively, so a second one (or a shard)
    is refused; shards share it and are refused only while an unsharded run holds it. Where the file system
    refuses flock (NFS without lockd, some Lustre mounts), nothing is known: yields False (docs/CLUSTER.md)."""
    out = Path(out)
    try:
        fd = os.open(out, os.O_RDONLY)
    except OSError:
        yield False
        return
    try:
        yield _claim(fd, out, sharded)
    finally:
        os.close(fd)   # releases the flock


def _claim(fd: int, out: Path, sharded: bool) -> bool:
    busy = ("another run is writing into this dataset (one writer per dataset unless sharded: --shard K/N); "
            "wait for it, or give another --out")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        if not sharded:
            raise FolderBusy(out, busy) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusy(out, "an unsharded run is writing into this dataset; wait for it") from None
        except OSError:
            return False
        return False
    except OSError:   # no flock here
        return False
    if sharded:
        fcntl.flock(fd, fcntl.LOCK_SH)   # other shards may join (an unsharded run may not)
    return True


def clean_temp_files(out, splits, alone: bool, stale_s: float = STALE_TEMP_S) -> None:
    """Remove temporaries a killed run left (atomic writers' hidden names): all of them when no other run writes
    into `out` (`alone`, from writer_claim), else only those untouched for `stale_s`: a younger one may be
    another shard's file being written right now."""
    cutoff = float("inf") if alone else time.time() - stale_s
    for split in splits:
        d = scene_dir(out, split)
        for sub in bop.MAP_DIRS + (".parts", ""):   # the folders render writes (maps.RENDERED)
            folder = d / sub if sub else d
            if folder.is_dir():
                for p in folder.glob(".*.*"):
                    with contextlib.suppress(FileNotFoundError):   # renamed or removed meanwhile
                        if p.is_file() and p.stat().st_mtime < cutoff:
                            p.unlink()


def undo_failed_run(out: Path, tasks: list[Task], was: str) -> None:
    """After a failure (full disk, Ctrl-C, a Blender error): drop this run's scratch. A folder that was new or
    empty before the run (`was`: "new", "empty" or "used") and holds no finished image and no other shard's
    scratch is emptied (and removed if new); finished images stay for --resume."""
    for t in tasks:
        shutil.rmtree(work_dir(out, t), ignore_errors=True)
    work = out / ".work"
    if work.is_dir() and not any(work.iterdir()):
        work.rmdir()
    if was == "used" or not out.is_dir() or work.exists() or any(out.glob("*/*/.parts/*.json")):
        return
    for p in list(out.iterdir()):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    if was == "new":
        with contextlib.suppress(OSError):
            out.rmdir()


def worker_threads(workers: int, threads: int | None = None) -> int:
    """CPU threads per Blender process: every core unless given. With several workers the processes overlap on
    purpose: each one's Python stretches (scene set-up, EXR and PNG writing, decode) leave cores to the others."""
    return threads if threads is not None else max(1, os.cpu_count() or 1)


def chunked(units: list, workers: int, chunk: int | None = None) -> list[list]:
    """Units in chunks of `chunk` (default: up to 16, so that every worker gets work), one Blender process each."""
    if chunk is None:
        chunk = max(1, min(16, math.ceil(len(units) / max(1, workers) / 2)))
    return [units[i:i + chunk] for i in range(0, len(units), chunk)]


def run_chunks(work, chunks: list[list], workers: int, desc: str, unit: str, progress: bool = True,
               weight=len) -> float:
    """`work(chunk)` for every chunk on `workers` threads with a progress bar advanced by `weight(chunk)`; the
    first failure cancels what has not started and is raised. Returns the seconds taken."""
    from ..progress import bar as progress_bar

    t0 = time.perf_counter()
    bar = progress_bar(total=sum(weight(c) for c in chunks), desc=desc, unit=unit, enabled=progress)
    slots = itertools.count()   # each thread's worker slot: its GPU on a node with several (jobs.worker_gpu)
    with cf.ThreadPoolExecutor(max_workers=max(1, workers), initializer=lambda: set_worker(next(slots))) as pool:
        futs = {pool.submit(work, c): c for c in chunks}
        try:
            for f in cf.as_completed(futs):
                f.result()
                bar.update(weight(futs[f]))
        except BaseException:
            for f in futs:
                f.cancel()
            raise
        finally:
            bar.close()
    return time.perf_counter() - t0
