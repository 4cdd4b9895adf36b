#!/bin/bash
# Render one BOP dataset with a SLURM job array: every task renders its share (--shard K/N) into the same folder
# (a shared file system), and the shards merge into the dataset one unsharded run writes. Then the finaliser
# checks that nothing is missing and writes the merged scene JSONs:
#
#   jid=$(sbatch --parsable scripts/slurm/render.sbatch configs/datasets/tod.yaml /shared/tod [render options])
#   sbatch --dependency=afterok:$jid scripts/slurm/finalise.sbatch render configs/datasets/tod.yaml /shared/tod [same options]
#
# Render options (--views, --workers, --models-dir, --device, ...) go to `matting-render render`: give the
# finaliser the same ones. A rerun of the whole array with the same arguments renders only what is missing.
#
# Edit for your cluster: the #SBATCH lines below (partition, array size = number of shards, time, CPUs, GPUs;
# command-line options of sbatch override them) and VENV (or export VENV=... when submitting).
#SBATCH --job-name=render
#SBATCH --array=0-31
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --output=%x_%A_%a.log
##SBATCH --partition=gpu
##SBATCH --gpus-per-task=1
set -euo pipefail

VENV=${VENV:-}            # the toolkit's virtual environment (.../.venv); empty: matting-render from PATH
MR=${VENV:+$VENV/bin/}matting-render
[ $# -ge 2 ] || { echo "usage: sbatch --array=0-N $0 CONFIG OUT [render options]" >&2; exit 2; }
CONFIG=$1 OUT=$2
shift 2

# This task's shard: `render --shard auto` reads SLURM_ARRAY_TASK_ID/MIN/MAX/STEP/COUNT (0-31, 1-32 and
# 0-310:10 all work; a list such as 1,5,9 is refused in one line).
SHARD=auto

echo "render $CONFIG -> $OUT: shard $SHARD on $(hostname)"
# --resume: a requeued or rerun task keeps the images it finished
exec "$MR" render --config "$CONFIG" --out "$OUT" --shard "$SHARD" --resume "$@"
