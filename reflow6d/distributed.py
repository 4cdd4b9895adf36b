"""What reflow6d.train needs across the processes of a torchrun: the number of ranks, a mean of logged values
over them, every rank's object gathered, and a debug dump of what each rank drew and holds
(REFLOW6D_DEBUG_DUMP=DIR, for tests/test_ddp.py). One process: each is a no-op."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

DEBUG_DUMP_ENV = "REFLOW6D_DEBUG_DUMP"


def world() -> int:
    """Processes in the process group (1 without one)."""
    import torch.distributed as dist

    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def mean_over_ranks(values: dict, device) -> dict:
    """{name: float} averaged over the processes (as they are on one): one all-reduce in float64, so a mean of
    two ranks is (a + b) / 2 exactly."""
    if world() == 1:
        return dict(values)
    import torch
    import torch.distributed as dist

    t = torch.tensor(list(values.values()), dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return dict(zip(values, (t / world()).tolist()))


def gather(obj) -> list | None:
    """Every rank's `obj` (on every rank), in rank order; None on one process."""
    if world() == 1:
        return None
    import torch.distributed as dist

    out = [None] * world()
    dist.all_gather_object(out, obj)
    return out


def params_sha256(model) -> str:
    """sha256 of the parameters' bytes in order (not the buffers: DDP broadcasts BatchNorm statistics from rank 0
    before each forward pass, and each rank's last forward pass updates its own)."""
    h = hashlib.sha256()
    for name, p in model.named_parameters():
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class DebugDump:
    """DIR/rank<R>.jsonl: per iteration the dataset indices of this rank's batch and, where a row was logged,
    its own loss terms; at the end the checksum of its parameters."""

    def __init__(self, path: Path, model):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.fh, self.model = open(path, "a"), model     # closed by close()

    @classmethod
    def from_env(cls, rank: int, model) -> DebugDump | None:
        folder = os.environ.get(DEBUG_DUMP_ENV)
        return cls(Path(folder) / f"rank{rank}.jsonl", model) if folder else None

    def step(self, iteration: int, batch: dict, terms: dict | None) -> None:
        rec = {"iteration": iteration, "index": [int(i) for i in batch["index"].tolist()], "terms": terms}
        self.fh.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        self.fh.write(json.dumps({"params_sha256": params_sha256(self.model)}) + "\n")
        self.fh.close()
