"""Inference ms per crop on the CPU for each way of running the network, and training it/s with data loading apart.

Inference (ResNet-18, input 256, head 256, batch 1 by default): every option runs the same random network (BatchNorm
statistics randomised, so folding is not trivial) on the same crop, in one process, interleaved round by round;
medians of the repeats (and the fastest), ratio to PyTorch eager (inference_mode + channels_last: runtime torch,
Predictor's only path before issue 13), max abs difference from eager over the outputs the pose is decoded from
(mask, flow, rho, rot6d, site). Build, export and compile times are reported apart. "predict" rows time
Predictor.predict end to end (crop + network + pose decoding) with each runtime (auto = onnx on the CPU).
Training: iterations/s of one step (forward, losses, backward, Ranger; synthetic batch, bench/train_speed.py) and
the data loader's seconds per batch (reflow6d.data.BOPMatteDataset through a DataLoader as training builds it, on
--data or on the tests' synthetic BOP fixture at 640x480), at input 128 and 256.
Prints one table and writes bench/results/infer_speed.json (machine, versions, load average). On a shared machine
compare ratios within one run, not absolute numbers across runs.
"""
from __future__ import annotations

import argparse
import os

# libgomp threads spin while waiting by default: on a shared machine that turns 2-thread timings into noise
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import copy  # noqa: E402
import io as io_bytes  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from train_speed import bench_loader, bench_train  # noqa: E402

from matting_render import io  # noqa: E402
from reflow6d.config import Config  # noqa: E402
from reflow6d.infer import POSE_KEYS, OnnxNetwork, Predictor, export_onnx, onnx_session  # noqa: E402
from reflow6d.model import BasicBlock, ReFlow6D, ResNet  # noqa: E402

OUT = ROOT / "bench" / "results" / "infer_speed.json"
EXACT = 1e-4    # the tolerance a default path must keep against eager


def randomise_batchnorm(model, seed: int = 0):
    """Running statistics and affine parameters of every BatchNorm drawn at random (fresh ones are 0 / 1)."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(0.1 * torch.randn(c, generator=g))
            m.running_var.copy_(0.5 + torch.rand(c, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(c, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(c, generator=g))
    return model


def fold_batchnorm(model):
    """An eval copy of `model` with each BatchNorm of the torch-only ResNet folded into the conv before it (exact
    up to rounding). GroupNorm (head, Patch-PnP) normalises by each sample's own statistics: no conv can absorb it."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = copy.deepcopy(model).eval()
    pairs = {BasicBlock: (("conv1", "bn1"), ("conv2", "bn2")), ResNet: (("conv1", "bn1"),)}
    for m in folded.modules():
        for conv, bn in pairs.get(type(m), ()):
            setattr(m, conv, fuse_conv_bn_eval(getattr(m, conv), getattr(m, bn)))
            setattr(m, bn, torch.nn.Identity())
        if isinstance(m, BasicBlock) and m.downsample is not None:
            m.downsample = torch.nn.Sequential(fuse_conv_bn_eval(m.downsample[0], m.downsample[1]))
    return folded


def _eager(model, layout=torch.channels_last, mode=torch.inference_mode):
    net = copy.deepcopy(model).to(memory_format=layout)

    def run(x):
        with mode():
            return net(x.contiguous(memory_format=layout))
    return run


def _threads(fn, n):
    def run(x):
        old = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            return fn(x)
        finally:
            torch.set_num_threads(old)
    return run


def _jit(model, x, optimize):
    layout = torch.contiguous_format if optimize else torch.channels_last
    net = copy.deepcopy(model).to(memory_format=layout)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")   # TorchScript's deprecation notices
        keys = tuple(k for k in POSE_KEYS if k in net(x))
        frozen = torch.jit.freeze(torch.jit.trace(_Tuple(net, keys), x.contiguous(memory_format=layout),
                                                  check_trace=False).eval())
        if optimize:
            frozen = torch.jit.optimize_for_inference(frozen)

    def run(x):
        with torch.no_grad():
            return dict(zip(keys, frozen(x.contiguous(memory_format=layout))))
    return run


class _Tuple(torch.nn.Module):
    def __init__(self, net, keys):
        super().__init__()
        self.net, self.keys = net, keys

    def forward(self, x):
        out = self.net(x)
        return tuple(out[k] for k in self.keys)


def _compiled(model, x, freezing):
    import torch._inductor.config as inductor

    torch._dynamo.reset()   # else the second compile reuses the first's graph
    inductor.freezing, inductor.force_disable_caches = freezing, True   # cold compile times, as on first use
    net = torch.compile(copy.deepcopy(model).to(memory_format=torch.channels_last))

    def run(x):
        with torch.no_grad():
            return net(x.contiguous(memory_format=torch.channels_last))
    run(x)   # compiles
    return run


def _onnx(model, N, threads, spinning=False):
    net = OnnxNetwork(model, N, threads=threads)
    if spinning:   # the same graph, threads busy-waiting between ops (ONNX Runtime's default)
        buf = io_bytes.BytesIO()
        export_onnx(model, N, buf)
        net.session = onnx_session(buf.getvalue(), threads, spinning=True)
    coord, idx = torch.zeros(1, 2, N // 4, N // 4), torch.zeros(1, dtype=torch.long)
    return lambda x: net(x, coord, idx)


def _bf16(model):
    run = _eager(model)

    def bf16(x):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return run(x)
    return bf16


def build_options(model, x, a):
    """[(name, callable or None, seconds to build, note)]: every option that builds here."""
    N, th = x.shape[-1], a.threads
    makers = [("eager (reference)", lambda: _eager(model), ""),
              ("eager, NCHW", lambda: _eager(model, torch.contiguous_format), ""),
              ("eager, no_grad", lambda: _eager(model, mode=torch.no_grad), ""),
              ("eager, 1 thread", lambda: _threads(_eager(model), 1), ""),
              ("BN folded into the convs", lambda: _eager(fold_batchnorm(model)), ""),
              ("jit trace + freeze", lambda: _jit(model, x, False), ""),
              ("jit freeze + optimize_for_inference", lambda: _jit(model, x, True), "")]
    if not a.skip_compile:
        makers += [("torch.compile (inductor)", lambda: _compiled(model, x, False), "compile"),
                   ("torch.compile, freezing", lambda: _compiled(model, x, True), "compile")]
    makers += [("onnxruntime (default on the CPU)", lambda: _onnx(model, N, th), "export + session"),
               ("onnxruntime, spinning threads", lambda: _onnx(model, N, th, True), "export + session"),
               ("onnxruntime, 1 thread", lambda: _onnx(model, N, 1), "export + session"),
               ("bf16 autocast (AMX), not exact", lambda: _bf16(model), "")]
    out = []
    for name, make, what in makers:
        t0 = time.perf_counter()
        try:
            fn = make()
        except Exception as e:  # noqa: BLE001 -- an option that does not build here is reported, not fatal
            out.append((name, None, 0.0, f"fails: {type(e).__name__}: {str(e).splitlines()[0][:160]}"))
            continue
        out.append((name, fn, time.perf_counter() - t0, what))
        print(f"  built {name} in {time.perf_counter() - t0:.1f} s", flush=True)
    return out


def time_interleaved(fns: dict, x, repeats: int) -> dict:
    """{name: [seconds]}: one call of each per round, the order rotated every round; two warm-up calls each."""
    for fn in fns.values():
        fn(x)
        fn(x)
    times = {k: [] for k in fns}
    names = list(fns)
    for r in range(repeats):
        for k in names[r % len(names):] + names[:r % len(names)]:
            t0 = time.perf_counter()
            fns[k](x)
            times[k].append(time.perf_counter() - t0)
    return times


def max_diff(out: dict, ref: dict) -> float:
    return max(float((out[k].float() - ref[k]).abs().max()) for k in POSE_KEYS if k in ref)


def bench_inference(a, N: int, head: int) -> list[dict]:
    cfg = Config()
    cfg.model.backbone, cfg.model.head_channels, cfg.data.input_res = a.backbone, head, N
    torch.manual_seed(0)
    model = randomise_batchnorm(ReFlow6D(cfg.model, N)).eval()
    x = torch.randn(1, 3, N, N, generator=torch.Generator().manual_seed(1))
    print(f"{a.backbone}, input {N}, head {head}:", flush=True)
    options = build_options(model, x, a)
    fns = {name: fn for name, fn, _, _ in options if fn is not None}
    ref = fns["eager (reference)"](x)
    diffs = {k: max_diff(fn(x), ref) for k, fn in fns.items()}
    fns.update(predict_rows(model, cfg))
    times = time_interleaved(fns, x, a.repeats)
    base = statistics.median(times["eager (reference)"])
    rows = []
    for name, fn, build_s, what in options + [(k, fns[k], 0.0, "crop + network + pose") for k in fns
                                              if k.startswith("predict")]:
        ms = 1000 * statistics.median(times[name]) if fn else None
        rows.append({"input_res": N, "head_channels": head, "option": name, "ms": ms and round(ms, 1),
                     "ratio": ms and round(ms / 1000 / base, 3), "ms_min": fn and round(1000 * min(times[name]), 1),
                     "max_abs_diff": diffs.get(name), "exact": diffs[name] <= EXACT if name in diffs else None,
                     "build_s": round(build_s, 1), "note": what})
    return rows


def predict_rows(model, cfg) -> dict:
    """Predictor.predict on one box of a 640x480 image, per runtime (its own timing, crop to pose)."""
    rgb = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    out = {}
    for runtime in ("torch", "onnx"):
        p = Predictor(copy.deepcopy(model), cfg, [1], runtime=runtime)
        out[f"predict, runtime {runtime}"] = lambda x, p=p: p.predict(rgb, K, [(250, 180, 120, 110)], [1])
    return out


def bench_training(a) -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="reflow6d-bench-") as tmp:
        data = Path(a.data) if a.data else _fixture(Path(tmp))
        return [_train_row(a, data, N, head) for N, head in ((128, 128), (128, 256), (256, 256))]


def _train_row(a, data: Path, N: int, head: int) -> dict:
    cfg = Config()
    cfg.model.backbone, cfg.model.head_channels, cfg.data.input_res = a.backbone, head, N
    step = bench_train(cfg, N, a.batch, a.train_iters)
    load = bench_loader(cfg, data, a.batch, a.loader_batches)
    print(f"  train {N}/{head}: step {step:.3f} it/s, loader {load:.3f} s/batch", flush=True)
    return {"input_res": N, "head_channels": head, "batch": a.batch, "step_it_per_s": round(step, 3),
            "loader_s_per_batch": round(load, 3), "it_per_s_with_loader": round(1 / (1 / step + load), 3),
            "data": a.data or "tests/bop_fixture.py, 8 views 640x480", "num_workers": cfg.data.num_workers}


def _fixture(tmp: Path) -> Path:
    from tests.bop_fixture import write_fixture

    return write_fixture(tmp / "bop", n_images=8, width=640, height=480)


def print_table(res: dict) -> None:
    print(f"\n{'input/head':10} {'inference option':36} {'ms/crop':>8} {'x eager':>8} {'min ms':>7} {'max|diff|':>10} "
          f"{'build s':>8}  note")
    fmt = lambda v, f, w: format(v, f).rjust(w) if v is not None else "-".rjust(w)
    for r in res["inference"]:
        print(f"{str(r['input_res']) + '/' + str(r['head_channels']):10} {r['option']:36} {fmt(r['ms'], '.1f', 8)} "
              f"{fmt(r['ratio'], '.2f', 8)} {fmt(r['ms_min'], '.1f', 7)} {fmt(r['max_abs_diff'], '.1e', 10)} "
              f"{r['build_s']:8.1f}  {r['note']}")
    if res.get("training"):
        print(f"\n{'training (batch ' + str(res['training'][0]['batch']) + ')':38} {'step it/s':>10} "
              f"{'loader s/batch':>15} {'it/s with loader':>17}")
        for r in res["training"]:
            print(f"{'input ' + str(r['input_res']) + ', head ' + str(r['head_channels']):38} "
                  f"{r['step_it_per_s']:10.3f} {r['loader_s_per_batch']:15.3f} {r['it_per_s_with_loader']:17.3f}")


def gflop_per_crop(backbone: str, N: int, head: int) -> float:
    """FLOPs of one forward at batch 1 (torch.utils.flop_counter: convs and matmuls, 2 per multiply-add)."""
    from torch.utils.flop_counter import FlopCounterMode

    cfg = Config()
    cfg.model.backbone, cfg.model.head_channels = backbone, head
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        ReFlow6D(cfg.model, N).eval()(torch.zeros(1, 3, N, N))
    return counter.get_total_flops() / 1e9


def sgemm_gflops(threads: int, n: int = 2048) -> float:
    """The fastest of 5 float32 n x n matmuls on `threads` threads, GFLOP/s: the ceiling of any exact convolution."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = min(_timed(lambda: a @ b) for _ in range(6))
    torch.set_num_threads(old)
    return 2 * n ** 3 / best / 1e9


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def machine(threads: int) -> dict:
    import onnxruntime

    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor())
    load = os.getloadavg()
    return {"cpu": cpu, "cpu_count": os.cpu_count(), "threads": threads, "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "load_average_at_start": load,
            "loaded": load[0] > 0.5, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "sgemm_gflops_1_thread": round(sgemm_gflops(1)), f"sgemm_gflops_{threads}_threads": round(
                sgemm_gflops(threads))}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--nets", default="256/256,128/128", help="input/head pairs (issue 13: 256/256; CPU config: "
                                                                "128/128)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--skip-compile", action="store_true", help="leave out torch.compile (a minute to compile)")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--train-iters", type=int, default=3)
    ap.add_argument("--loader-batches", type=int, default=4)
    ap.add_argument("--data", default=None, help="BOP dataset with mattes for the loader timing (default: fixture)")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    nets = [tuple(int(v) for v in pair.split("/")) for pair in a.nets.split(",")]
    res = {"machine": machine(a.threads), "network": {"backbone": a.backbone, "batch": 1, "gflop_per_crop": {
        f"{N}/{head}": round(gflop_per_crop(a.backbone, N, head), 2) for N, head in nets}}}
    res["inference"] = [row for N, head in nets for row in bench_inference(a, N, head)]
    res["training"] = [] if a.skip_train else bench_training(a)
    res["machine"]["load_average_at_end"] = os.getloadavg()
    print_table(res)
    io.write_json(a.out, res)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
