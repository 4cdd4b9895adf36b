#!/bin/bash
# The job after a render or annotate array: checks that the array left nothing to do and writes the merged
# scene JSONs (render: scene_gt/_info/_camera/_rfa.json and test_targets_bop19.json; annotate: scene_rfa.json
# and the IoU report), which also repairs a merge that a file system without locking may have raced.
#
#   sbatch --dependency=afterok:$jid scripts/slurm/finalise.sbatch render CONFIG OUT [the array's render options]
#   sbatch --dependency=afterok:$jid scripts/slurm/finalise.sbatch annotate DATASET SPLIT [the array's options]
#
# The check is the command itself with --resume: it renders (annotates) only what has no finished record and
# says how many ("rendered 0 images ..." / "annotated 0 instances ..."). 0: complete, exit 0. More than 0: the
# array had left holes; this job has now filled them (the dataset is complete) but exits 3 so that the gap is
# seen. With FILL=1 (sbatch --export=ALL,FILL=1 --dependency=afterany:$jid ...) it is the repair job instead:
# it fills whatever failed or killed tasks left and exits 0.
#
# Edit for your cluster: the #SBATCH lines (partition, time, CPUs, GPUs) and VENV (or export it when submitting).
#SBATCH --job-name=finalise
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --output=%x_%j.log
##SBATCH --partition=gpu
##SBATCH --gpus-per-task=1
set -euo pipefail

VENV=${VENV:-}            # the toolkit's virtual environment (.../.venv); empty: matting-render from PATH
MR=${VENV:+$VENV/bin/}matting-render
usage="usage: sbatch --dependency=afterok:JOB $0 render CONFIG OUT | annotate DATASET SPLIT [options]"
[ $# -ge 3 ] || { echo "$usage" >&2; exit 2; }
case $1 in
    render) cmd=("$MR" render --config "$2" --out "$3" --resume); done_re='^rendered ([0-9]+) images' ;;
    annotate) cmd=("$MR" annotate "$2" --split "$3" --resume); done_re='^annotated ([0-9]+) instances' ;;
    *) echo "$usage" >&2; exit 2 ;;
esac
shift 3

log=$(mktemp)
trap 'rm -f "$log"' EXIT
"${cmd[@]}" "$@" | tee "$log"            # stderr (progress, warnings) goes to the job log as it is
line=$(grep -E "$done_re" "$log" | tail -1 || true)
[[ $line =~ $done_re ]] || { echo "finalise: no summary line from ${cmd[*]:0:2}" >&2; exit 1; }
left=${BASH_REMATCH[1]}
if [ "$left" = 0 ]; then
    echo "finalise: complete, the array left nothing to do; merged scene JSONs written"
elif [ "${FILL:-0}" = 1 ]; then
    echo "finalise: filled $left the array had left; complete now"
else
    echo "finalise: INCOMPLETE: the array left $left (rendered now, so the dataset is complete; check the array's logs and its shard count)" >&2
    exit 3
fi
