#!/usr/bin/env bash
# The learner on one GPU from a pack, at most 7 minutes (docs/ACCURACY.md, "GPU run"):
#   bench/gpu_learner.sh PACK OUT_DIR [--backbone timm:convnext_base] [--iterations N] [--smoke]
# Runs from the checkout with torch, numpy, OpenCV, tqdm (+ timm) only: no `pip install -e .`, PYTHONPATH=. instead.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: $0 PACK OUT_DIR [options of bench/gpu_learner.py]" >&2; exit 2; }
export PYTHONPATH=".${PYTHONPATH:+:$PYTHONPATH}"
PY="${PYTHON:-python3}"
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
exec timeout 420 "$PY" bench/gpu_learner.py --pack "$1" --out "$2" "${@:3}"
