"""`python -m reflow6d.learner train|evaluate`: the learner without click or PyYAML, for a machine that has only
torch, numpy, OpenCV (+ timm for timm backbones, tqdm): it trains and evaluates from a pack (`reflow6d pack`),
as `reflow6d train --data FILE` and `reflow6d evaluate --data FILE` do (docs/MODEL.md, the learner on a GPU).

The config is the one the pack was made with (every key, as stored in it) plus `--set SECTION.KEY=VALUE`
overrides, values read as JSON (numbers, true / false) or else as text. Bad input is one line, exit 2.
Under torchrun: `torchrun --nproc_per_node N -m reflow6d.learner train --data FILE --out DIR`.
"""
from __future__ import annotations

import argparse
import os
import sys

from matting_render.errors import InputError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m reflow6d.learner", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train from a pack file")
    t.add_argument("--data", required=True, help="pack file (reflow6d pack)")
    t.add_argument("--out", required=True, help="run folder (last.pt, log.csv, config.yaml)")
    t.add_argument("--obj", action="append", default=[], help="object name or id (repeatable); default: all")
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value (JSON or text)")
    t.add_argument("--iterations", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--device", help="auto, cpu, cuda or cuda:N")
    t.add_argument("--seed", type=int)
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument("--per-object", action="store_true", help="one model per object into OUT/<name>/")
    e = sub.add_parser("evaluate", help="BOP scores of checkpoints on a pack's test crops")
    e.add_argument("--data", required=True, help="pack file")
    e.add_argument("--checkpoint", action="append", required=True, help="checkpoint (.pt); repeatable")
    e.add_argument("--out", required=True, help="folder for metrics.json, metrics.md, the results CSV")
    e.add_argument("--device", default="cpu")
    e.add_argument("--runtime", default="torch", choices=("auto", "torch", "onnx"))
    e.add_argument("--method", default="reflow6d")
    e.add_argument("--no-vsd", action="store_true", help="skip VSD (AR_VSD and AR not reported)")
    return ap


def pack_config(pack, overrides=(), settings=()):
    """The config a pack was made with, `overrides` (--set texts, JSON values) and `settings` applied."""
    from matting_render.config_tree import json_value

    from .config import config_with_overrides

    return config_with_overrides(pack.meta["config"], pack.path, overrides, settings, parse_value=json_value)


def train_main(args) -> None:
    from .pack import read_pack
    from .train import plan_runs, run_summary, train

    options = {"--iterations": ("train.iterations", args.iterations),
               "--batch-size": ("train.batch_size", args.batch_size),
               "--device": ("train.device", args.device), "--seed": ("train.seed", args.seed)}
    settings = [(f"{opt} {v}", key, v) for opt, (key, v) in options.items() if v is not None]
    cfg = pack_config(read_pack(args.data), args.overrides, settings)
    for obj_specs, run_dir in plan_runs(args.data, args.obj, args.out, args.per_object):
        res = train(args.data, obj_specs, cfg, run_dir, resume=args.resume)
        if int(os.environ.get("RANK", "0")) == 0:
            print("\n".join(run_summary(res, run_dir)))


def evaluate_main(args) -> None:
    from .evaluate import evaluate_pack

    _, paths = evaluate_pack(args.data, args.checkpoint, args.out, args.method, args.device, not args.no_vsd,
                             runtime=args.runtime)
    print(paths["metrics_md"].read_text())
    print(f"wrote {paths['metrics_json']}, {paths['metrics_md']}, {paths['csv']}")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        (train_main if args.command == "train" else evaluate_main)(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:   # read-only folder, full disk: the file and the system's reason, one line
        print(f"error: {e.filename or '?'}: {e.strerror or e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
