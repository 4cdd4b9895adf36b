#!/bin/bash
# Mattes for the GT poses of an existing BOP dataset with a SLURM job array: every task annotates its share of
# the split's images (--shard K/N) beside the dataset's files (a shared file system). Then the finaliser checks
# that nothing is missing and rebuilds scene_rfa.json and the report:
#
#   jid=$(sbatch --parsable scripts/slurm/annotate.sbatch /shared/clearpose_bop test [annotate options])
#   sbatch --dependency=afterok:$jid scripts/slurm/finalise.sbatch annotate /shared/clearpose_bop test [same options]
#
# Annotate options (--models-dir, --obj, --rho-samples, --workers, --device, ...) go to `matting-render annotate`:
# give the finaliser the same ones (a record remembers the settings; --resume with others is refused).
#
# Edit for your cluster: the #SBATCH lines below (partition, array size = number of shards, time, CPUs, GPUs;
# command-line options of sbatch override them) and VENV (or export VENV=... when submitting).
#SBATCH --job-name=annotate
#SBATCH --array=0-31
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --output=%x_%A_%a.log
##SBATCH --partition=gpu
##SBATCH --gpus-per-task=1
set -euo pipefail

VENV=${VENV:-}            # the toolkit's virtual environment (.../.venv); empty: matting-render from PATH
MR=${VENV:+$VENV/bin/}matting-render
[ $# -ge 2 ] || { echo "usage: sbatch --array=0-N $0 DATASET SPLIT [annotate options]" >&2; exit 2; }
DATASET=$1 SPLIT=$2
shift 2

# This task's shard: `annotate --shard auto` reads SLURM_ARRAY_TASK_ID/MIN/MAX/STEP/COUNT (0-31, 1-32 and
# 0-310:10 all work; a list such as 1,5,9 is refused in one line).
SHARD=auto

echo "annotate $DATASET --split $SPLIT: shard $SHARD on $(hostname)"
# --resume: a requeued or rerun task keeps the instances it finished
exec "$MR" annotate "$DATASET" --split "$SPLIT" --shard "$SHARD" --resume "$@"
