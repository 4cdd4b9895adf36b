"""Training iterations/s and inference ms per crop on the CPU: ResNet-18/34, 128 and 256 input, head widths 256/128/64.

Synthetic tensors (the numbers measure the network, losses and Ranger, not the disk; bench_loader times the data
loader apart). Inference goes through reflow6d.infer.Predictor.predict with its default runtime (ONNX Runtime on
the CPU) on one box (crop + forward + pose decoding), batch 1, median of repeats; bench/infer_speed.py compares the
ways of running the network. Prints a table and writes bench/results/train_speed.json.
"""
from __future__ import annotations

import argparse
import os

# libgomp threads spin while waiting by default: on a shared machine that turns 2-thread timings into noise
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from matting_render import io
from reflow6d.config import Config
from reflow6d.infer import Predictor
from reflow6d.losses import PoseLossContext, compute_losses
from reflow6d.model import ReFlow6D
from reflow6d.ranger import Ranger

OUT = Path(__file__).resolve().parent / "results" / "train_speed.json"
LOADER_OUT = Path(__file__).resolve().parent / "results" / "train_loader.json"


class _Obj:
    def __init__(self):
        self.points = np.random.default_rng(0).normal(size=(3000, 3)) * 30
        self.info = {"diameter": 120.0}


def synthetic_batch(B, N):
    n = N // 4
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(B, 1, n, n)
    mask[:, :, n // 4:3 * n // 4, n // 4:3 * n // 4] = 1
    return {"img": torch.randn(B, 3, N, N, generator=g), "mask": mask, "valid": mask,
            "flow": 0.05 * torch.randn(B, 2, n, n, generator=g) * mask, "rho": torch.rand(B, 1, n, n, generator=g),
            "xyz": torch.rand(B, 3, n, n, generator=g), "xyz_valid": mask, "regions": (mask[:, 0] * 7).long(),
            "coord": torch.rand(B, 2, n, n, generator=g), "bg": torch.rand(B, 3, n, n, generator=g),
            "R": torch.eye(3).expand(B, 3, 3), "t": torch.tensor([[10.0, -5.0, 500.0]]).expand(B, 3),
            "site": torch.zeros(B, 3), "obj_index": torch.zeros(B, dtype=torch.long),
            "K": torch.tensor([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]).expand(B, 3, 3),
            "center": torch.tensor([[330.0, 235.0]]).expand(B, 2), "box_wh": torch.tensor([[80.0, 80.0]]).expand(B, 2),
            "side": torch.full((B,), 120.0)}


def bench_train(cfg: Config, N, batch, iters):
    model = ReFlow6D(cfg.model, N).to(memory_format=torch.channels_last)
    opt = Ranger(model.parameters(), lr=1e-4)
    ctx = PoseLossContext([_Obj()], cfg.loss.max_sym_disc_step)
    b = synthetic_batch(batch, N)
    times = []
    for i in range(iters + 1):
        t0 = time.perf_counter()
        out = model(b["img"].contiguous(memory_format=torch.channels_last), b["coord"])
        loss = compute_losses(out, b, cfg.loss, ctx, 1000.0)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:  # the first iteration warms up allocators
            times.append(time.perf_counter() - t0)
    return 1.0 / statistics.median(times)


def bench_loader(cfg: Config, data_root, batch, n_batches):
    """Seconds per batch of the training data loader (reflow6d.train's DataLoader, data.num_workers workers) on a
    BOP dataset with mattes: reading, crops, targets, augmentation. Median over n_batches after the first."""
    from matting_render.bop import resolve_obj_ids
    from reflow6d.data import BOPMatteDataset
    from reflow6d.model import input_normalisation
    from reflow6d.stream import DataStream, make_loader

    cfg.train.batch_size = batch
    ds = BOPMatteDataset(data_root, resolve_obj_ids(data_root, []), cfg.data, cfg.model.n_regions,
                         input_normalisation(cfg.model))
    batches = iter(DataStream(*make_loader(ds, cfg.train, 1, data_root)))
    times = []
    for i in range(n_batches + 1):
        t0 = time.perf_counter()
        next(batches)
        if i:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


# (name, --set overrides): the loader as it was (a fresh procedural background per sample, windows decoded every
# time, no workers), then each change; both augmentation recipes
LOADER_ROWS = [
    ("before", ["data.bg_bank=0", "data.cache=false", "data.num_workers=0"]),
    ("bank", ["data.bg_bank=512", "data.cache=false", "data.num_workers=0"]),
    ("bank+cache", ["data.bg_bank=512", "data.cache=true", "data.num_workers=0"]),
    ("bank+cache+1 worker", ["data.bg_bank=512", "data.cache=true", "data.num_workers=1"]),
]
AUGMENTATIONS = {"GDRNPP (colour 0.8, bg 0.5)": ["data.color_jitter=0.8", "data.bg_replace=0.5"],
                 "authors' (none)": ["data.color_jitter=0", "data.bg_replace=0"]}


def bench_loader_share(pack_path, sets, iters: int, warmup: int = 40) -> dict:
    """Real training steps from a pack (reflow6d.train's loader, _step): median seconds waiting for a batch and
    stepping, and the loader's share of the time (waiting / (waiting + stepping)). A worker's prefetch hides
    its work: only the wait counts. `warmup` iterations first (the bank fills, workers start)."""
    import tempfile

    from reflow6d import train as T
    from reflow6d.config import load_config
    from reflow6d.pack import read_pack

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "train" / "reflow6d_cpu.yaml",
                      sets + ["train.device=cpu", "train.grad_share_every=0", "train.tensorboard=false"])
    with tempfile.TemporaryDirectory() as tmp:
        run = T._build(pack_path, [], cfg, torch.device("cpu"), 0, 1, Path(tmp) / "last.pt", read_pack(pack_path))
        stream, waits, steps = iter(run.stream), [], []
        for i in range(warmup + iters):
            t0 = time.perf_counter()
            batch = next(stream)
            t1 = time.perf_counter()
            T._step(run, batch, i)
            if i >= warmup:
                waits.append(t1 - t0)
                steps.append(time.perf_counter() - t1)
    return {"wait_s": statistics.median(waits), "step_s": statistics.median(steps),
            "loader_share": sum(waits) / (sum(waits) + sum(steps))}


def loader_table(pack_path, iters: int, out) -> None:
    rows = []
    print(f"{'augmentation':28} {'loader':22} {'wait s':>7} {'step s':>7} {'share':>6}")
    for aug, aug_sets in AUGMENTATIONS.items():
        for name, sets in LOADER_ROWS:
            r = bench_loader_share(pack_path, aug_sets + sets, iters)
            rows.append({"augmentation": aug, "loader": name, "sets": aug_sets + sets, **r})
            print(f"{aug:28} {name:22} {r['wait_s']:7.3f} {r['step_s']:7.3f} {100 * r['loader_share']:5.1f}%",
                  flush=True)
    io.write_json(out, {"pack": str(pack_path), "iterations": iters, "threads": torch.get_num_threads(),
                        "cpu_count": os.cpu_count(), "platform": platform.platform(),
                        "load_average_at_end": os.getloadavg(), "rows": rows,
                        "note": "input 128, head 128, batch 8 (configs/train/reflow6d_cpu.yaml); medians after warm-up",
                        "target": "loader share < 10 % of the step"})
    print(f"wrote {out}")


def bench_infer(cfg: Config, N, repeats):
    cfg.data.input_res = N
    pred = Predictor(ReFlow6D(cfg.model, N), cfg, [1])
    rgb = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    times = [pred.predict(rgb, K, [(250, 180, 120, 110)], [1])[0]["time"] for _ in range(repeats + 1)][1:]
    return 1000 * statistics.median(times)  # Predictor runs under torch.inference_mode


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--train-iters", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--loader-pack", default=None,
                    help="only the data loader's share of real training steps from this pack (reflow6d pack)")
    ap.add_argument("--loader-iters", type=int, default=60)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.loader_pack:
        loader_table(a.loader_pack, a.loader_iters, LOADER_OUT)
        return
    rows = []
    print(f"{'backbone':9} {'input':>5} {'head':>4} {'train it/s':>10} {'infer ms/crop':>13} {'(1 thread)':>10}")
    for backbone in ("resnet18", "resnet34"):
        for N in (128, 256):
            for head in (256, 128, 64):
                cfg = Config()
                cfg.model.backbone, cfg.model.head_channels = backbone, head
                # one thread too: on a shared machine, oversubscribed OpenMP threads spin and distort timings
                torch.set_num_threads(1)
                ms1 = bench_infer(cfg, N, a.repeats)
                torch.set_num_threads(a.threads)
                ms = bench_infer(cfg, N, a.repeats)
                its = bench_train(cfg, N, a.batch, a.train_iters)
                rows.append({"backbone": backbone, "input_res": N, "head_channels": head, "batch": a.batch,
                             "train_it_per_s": round(its, 3), "infer_ms_per_crop": round(ms, 1),
                             "infer_ms_per_crop_1thread": round(ms1, 1)})
                print(f"{backbone:9} {N:5d} {head:4d} {its:10.3f} {ms:13.1f} {ms1:10.1f}", flush=True)
    res = {"device": "cpu", "threads": a.threads, "cpu_count": os.cpu_count(), "torch": torch.__version__,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
           "platform": platform.platform(), "load_average_at_end": os.getloadavg(), "rows": rows,
           "note": "channels_last; train = forward + all losses + backward + Ranger step on synthetic tensors",
           "target": "infer <= 50 ms per crop at 256"}
    io.write_json(a.out, res)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
