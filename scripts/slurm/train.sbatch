#!/bin/bash
# Train ReFlow6D with DistributedDataParallel on one or several nodes: one torchrun per node (srun), the
# rendezvous on the job's first node, one process per GPU (NCCL), or NPROC CPU processes per node (gloo; pass
# --device cpu). reflow6d.train reads torchrun's RANK / LOCAL_RANK / WORLD_SIZE / MASTER_ADDR; batch_size is per
# process, so the global batch is batch_size x processes.
#
#   sbatch scripts/slurm/train.sbatch --data /shared/tod --config configs/train/reflow6d.yaml --out runs/tod [train options]
#   sbatch --nodes=1 --export=ALL,NPROC=2 scripts/slurm/train.sbatch --data D --out R --device cpu ...   # CPU
#
# Every argument goes to `reflow6d train`. --resume continues from OUT/last.pt (a requeued job: add it).
# TORCHRUN_OPTS: more torchrun options, e.g. "--log-dir DIR --tee 3" keeps every rank's output in DIR.
#
# Edit for your cluster: the #SBATCH lines below (partition, nodes, GPUs per node, CPUs, time; sbatch's options
# override them) and VENV (or export VENV=... when submitting).
#SBATCH --job-name=train
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=24:00:00
#SBATCH --output=%x_%j.log
##SBATCH --partition=gpu
##SBATCH --gpus-per-node=4
set -euo pipefail

VENV=${VENV:-}            # the toolkit's virtual environment (.../.venv); empty: torchrun from PATH
TORCHRUN=${VENV:+$VENV/bin/}torchrun

# processes per node: the node's GPUs when the job has some, else NPROC (default 1) CPU processes
NPROC=${SLURM_GPUS_ON_NODE:-${NPROC:-1}}
# CPU threads per process: the task's CPUs shared out (torchrun alone would set 1)
threads=$(( ${SLURM_CPUS_PER_TASK:-$NPROC} / NPROC ))
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(( threads > 0 ? threads : 1 ))}
MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -1)
MASTER_PORT=${MASTER_PORT:-$(( 20000 + SLURM_JOB_ID % 20000 ))}   # per job: two jobs on one node do not clash
export MASTER_ADDR MASTER_PORT

echo "train: $SLURM_NNODES node(s) x $NPROC process(es), rendezvous $MASTER_ADDR:$MASTER_PORT, $OMP_NUM_THREADS threads each"
# one torchrun per node; each starts NPROC ranks and joins the c10d rendezvous on the first node
srun --ntasks-per-node=1 --kill-on-bad-exit=1 \
    "$TORCHRUN" --nnodes="$SLURM_NNODES" --nproc_per_node="$NPROC" \
    --rdzv_backend=c10d --rdzv_endpoint="$MASTER_ADDR:$MASTER_PORT" --rdzv_id="$SLURM_JOB_ID" ${TORCHRUN_OPTS:-} \
    -m reflow6d.cli train "$@"
