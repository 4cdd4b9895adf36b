"""The learner on one GPU, from a pack: training it/s in float32 and under bf16 autocast, crop inference ms, and the
BOP scores of the run; one JSON and one markdown table in OUT. Needs only torch, numpy, OpenCV, tqdm (+ timm for
timm backbones): run it from the checkout (`PYTHONPATH=.`), through bench/gpu_learner.sh (docs/ACCURACY.md).

Paper scale: the pack's input_res (256 when packed so, else 128), head 256, ResNet-34 (or --backbone
timm:convnext_base), random init, a fixed number of iterations per run. Without CUDA, or with --smoke, a tiny CPU
run of the same steps (seconds) so that the script is tested where no GPU is.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from reflow6d.evaluate import evaluate_pack
from reflow6d.learner import pack_config
from reflow6d.pack import read_pack
from reflow6d.train import train


def _kornia() -> bool:
    try:
        import kornia.augmentation  # noqa: F401
    except ImportError:
        return False
    return True


def _settings(args, smoke: bool, device: str) -> list[tuple[str, str, object]]:
    """(label, SECTION.KEY, value) of the run, on top of the pack's config."""
    s = {"model.backbone": "resnet18" if smoke else args.backbone, "model.pretrained": False,
         "model.head_channels": 32 if smoke else 256, "train.iterations": args.iterations or (4 if smoke else 1000),
         "train.batch_size": 2 if smoke else args.batch_size, "train.warmup_iters": 1 if smoke else 100,
         "train.log_every": 1 if smoke else 50, "train.ckpt_every": 10 ** 6, "train.device": device,
         "data.num_workers": 0 if smoke else min(8, os.cpu_count() or 1)}
    if not _kornia():   # the GPU machine has no kornia: no colour sequence (background replacement stays)
        s["data.color_jitter"] = 0.0
    return [(f"bench {k}", k, v) for k, v in s.items()]


def iterations_per_s(log_csv: Path) -> float:
    """it/s between the first and the last logged iteration (start-up, workers and the first step left out)."""
    rows = [ln.split(",") for ln in log_csv.read_text().splitlines()]
    head = rows[0]
    it, ts = head.index("iteration"), head.index("time_s")
    (i0, t0), (i1, t1) = [(int(r[it]), float(r[ts])) for r in (rows[1], rows[-1])]
    return (i1 - i0) / max(t1 - t0, 1e-9)


def crop_ms(checkpoint: Path, pack, device: str, amp: str, repeats: int) -> float:
    """Median ms of Predictor.predict_crops on one test crop (crop, network, pose; batch 1)."""
    from reflow6d.data import crop_for_inference
    from reflow6d.evaluate import pack_jobs
    from reflow6d.infer import Predictor, torch_network
    from reflow6d.model import input_normalisation

    p = Predictor.from_checkpoint(checkpoint, device=device, runtime="torch")
    p.network = torch_network(p.model, amp)
    (obj_id, _, (win, rec)) = next(iter(pack_jobs(pack, [p]).values()))[0]
    d, norm = p.cfg.data, input_normalisation(p.cfg.model)
    times = []
    for i in range(repeats + 5):
        t0 = time.perf_counter()
        crop = crop_for_inference(win, rec.bbox, d.input_res, d.pad_scale, norm,
                                  window=(rec.image_wh, rec.frame_scale, rec.frame_offset))
        p.predict_crops([crop], rec.K, rec.image_wh, [obj_id], t0)
        if i >= 5:   # warm-up: cuDNN picks its kernels
            times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def markdown(res: dict) -> str:
    it, ms = res["it_per_s"], res["crop_ms"]
    rows = [("card", res["device_name"]), ("torch / CUDA", f"{res['torch']} / {res['cuda']}"),
            ("pack", f"{res['pack']} (input {res['input_res']}, {res['n_train']} training windows)"),
            ("network", f"{res['backbone']}, head {res['head_channels']}, random init, batch {res['batch_size']}"),
            ("iterations per run", res["iterations"]),
            ("train it/s float32 / bf16", f"{it['none']:.2f} / {it['bf16']:.2f} (x{it['bf16'] / it['none']:.2f})"),
            ("crop inference ms float32 / bf16", f"{ms['none']:.2f} / {ms['bf16']:.2f}"),
            ("AR / AR_VSD / AR_MSSD / AR_MSPD (float32 run)", " / ".join(_pct(res["scores"]["none"][k]) for k in
                                                                        ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"))),
            ("ADD(-S) 0.1d float32 / bf16 run", f"{_pct(res['scores']['none']['ADD(-S) 0.1d'])} / "
                                                f"{_pct(res['scores']['bf16']['ADD(-S) 0.1d'])}"),
            ("colour sequence", "on" if res["color_jitter"] else "off (the stock recipe, or no kornia)"),
            ("smoke run", res["smoke"])]
    return "| quantity | value |\n| --- | --- |\n" + "".join(f"| {a} | {b} |\n" for a, b in rows)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pack", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--smoke", action="store_true", help="tiny CPU run (also without CUDA)")
    ap.add_argument("--backbone", default="resnet34", help="resnet34 or timm:convnext_base")
    ap.add_argument("--iterations", type=int, default=None, help="per run (default 1000; smoke 4)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=50, help="inference timing repeats")
    args = ap.parse_args(argv)
    smoke = args.smoke or not torch.cuda.is_available()
    device = "cpu" if smoke else "cuda"
    if not smoke:
        torch.backends.cudnn.benchmark = True
    pack = read_pack(args.pack)
    settings = _settings(args, smoke, device)
    res = {"device_name": torch.cuda.get_device_name(0) if device == "cuda" else "CPU (smoke)",
           "torch": torch.__version__, "cuda": torch.version.cuda, "python": sys.version.split()[0],
           "numpy": np.__version__, "pack": str(args.pack), "smoke": smoke, "it_per_s": {}, "crop_ms": {},
           "scores": {}}
    for amp in ("none", "bf16"):
        cfg = pack_config(pack, settings=settings + [("bench train.amp", "train.amp", amp)])
        run = args.out / f"run_{amp}"
        train(args.pack, [], cfg, run, progress=False)
        res["it_per_s"][amp] = iterations_per_s(run / "log.csv")
        res["crop_ms"][amp] = crop_ms(run / "last.pt", pack, device, amp, 3 if smoke else args.repeats)
        m, _ = evaluate_pack(args.pack, run / "last.pt", run / "eval", device=device, runtime="torch", progress=False)
        res["scores"][amp] = {k: m[k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")}
        res["scores"][amp]["ADD(-S) 0.1d"] = m["ADD(-S)"]["0.1"]
    res.update(input_res=cfg.data.input_res, n_train=pack.meta["train"]["n"], backbone=cfg.model.backbone,
               head_channels=cfg.model.head_channels, batch_size=cfg.train.batch_size,
               iterations=cfg.train.iterations, color_jitter=cfg.data.color_jitter, num_workers=cfg.data.num_workers)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gpu_learner.json").write_text(json.dumps(res, indent=1) + "\n")
    (args.out / "gpu_learner.md").write_text(markdown(res))
    print(markdown(res))
    print(f"wrote {args.out / 'gpu_learner.json'}, {args.out / 'gpu_learner.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
