"""The training data as a stream of batches (reflow6d.train): shuffled full batches epoch after epoch, one
process's share under DDP, and a state a checkpoint stores so that a resumed run draws exactly the batches the
uninterrupted one would have."""
from __future__ import annotations

import itertools

from matting_render.errors import InputError

MAX_REPEATS = 4    # a batch may exceed the training set (drawn with replacement) up to this factor


def make_loader(ds, tc, world: int, data_root, device=None):
    """(loader, sampler): shuffled full batches; one process's share of the set under DDP. With data.num_workers,
    worker processes (kept across epochs) prepare batches while the device steps; each draws its own
    augmentation stream (CropDataset.rng: seeded from the worker's torch seed). Page-locked batches on CUDA."""
    import torch

    if tc.batch_size > MAX_REPEATS * len(ds):   # a batch of mostly repeats whose memory buys nothing
        raise InputError(data_root, f"train.batch_size {tc.batch_size} is more than {MAX_REPEATS} times the "
                                    f"{len(ds)} training instances; lower train.batch_size")
    if world > 1:
        sampler = torch.utils.data.distributed.DistributedSampler(ds, shuffle=True, seed=tc.seed)
    else:
        sampler = torch.utils.data.RandomSampler(ds, replacement=len(ds) < tc.batch_size,
                                                 num_samples=max(len(ds), tc.batch_size),
                                                 generator=torch.Generator().manual_seed(tc.seed))
    workers = ds.cfg.num_workers
    sampler = SkippingSampler(sampler)
    loader = torch.utils.data.DataLoader(ds, batch_size=tc.batch_size, sampler=sampler, drop_last=True,
                                         num_workers=workers, persistent_workers=workers > 0,
                                         pin_memory=getattr(device, "type", "cpu") == "cuda")
    if len(loader) == 0:  # DistributedSampler splits the set: each process needs one full batch
        raise InputError(data_root, f"{len(ds)} instances are fewer than {world} process(es) x batch "
                                    f"{tc.batch_size}; lower train.batch_size")
    return loader, sampler


class SkippingSampler:
    """The loader's sampler, whose next epoch may begin `skip` indices in: a resumed run continues the epoch it
    was checkpointed in instead of starting a new one (or replaying the first)."""

    def __init__(self, base):
        self.base, self.skip = base, 0

    def __iter__(self):
        skip, self.skip = self.skip, 0
        yield from itertools.islice(self.base, skip, None)

    def __len__(self) -> int:
        return len(self.base)

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(epoch)


class DataStream:
    """Batches forever, epoch after epoch (reshuffled), with a state a checkpoint stores: the epoch, the batches
    drawn in it, the shuffling generator as the epoch began, the augmentation generator and torch's. Restored, a
    killed run draws exactly the batches the uninterrupted run would have (data.num_workers 0; under torchrun the
    checkpoint holds every rank's state; with worker processes the order of the instances is restored and the
    augmentation streams start anew)."""

    def __init__(self, loader, sampler: SkippingSampler):
        self.loader, self.sampler = loader, sampler
        self.epoch, self.in_epoch = 0, 0
        self._epoch_start = None       # the shuffling generator's state when this epoch's order was drawn
        self._torch_state = None       # to set once the resumed epoch's loader iterator exists

    def _generator(self):
        return getattr(self.sampler.base, "generator", None)

    def __iter__(self):
        import torch

        while True:
            self.sampler.set_epoch(self.epoch)
            gen = self._generator()
            self._epoch_start = gen.get_state().clone() if gen is not None else None
            batches = iter(self.loader)     # draws the loader's base seed from torch's generator
            if self._torch_state is not None:
                torch.set_rng_state(self._torch_state)
                self._torch_state = None
            for batch in batches:
                self.in_epoch += 1
                yield batch
            self.epoch, self.in_epoch = self.epoch + 1, 0

    def state(self) -> dict:
        import torch

        ds = self.loader.dataset
        st = {"epoch": self.epoch, "in_epoch": self.in_epoch, "batch_size": self.loader.batch_size,
              "torch": torch.get_rng_state()}
        if self._epoch_start is not None:
            st["sampler"] = self._epoch_start
        if self.loader.num_workers == 0 and getattr(ds, "_rng", None) is not None:
            st["augment"] = ds.rng.bit_generator.state
        return st

    def restore(self, st: dict) -> None:
        self.epoch, self.in_epoch = int(st["epoch"]), int(st["in_epoch"])
        self.sampler.skip = self.in_epoch * int(st["batch_size"])
        gen = self._generator()
        if gen is not None and "sampler" in st:
            gen.set_state(st["sampler"])
        if "augment" in st and self.loader.num_workers == 0:
            self.loader.dataset.rng.bit_generator.state = st["augment"]
        self._torch_state = st["torch"]
