#!/usr/bin/env bash
# A one-node SLURM cluster on localhost (Debian's slurm-wlm: munged + slurmctld + slurmd), for the cluster test
# and for trying the job scripts on one machine (docs/CLUSTER.md).
#
#   scripts/slurm/local_cluster.sh start|stop|status [STATE_DIR]
#
# STATE_DIR (default $SLURM_LOCAL_STATE or /tmp/matting-slurm) holds everything: slurm.conf, the munge key and
# socket, spool, logs, pid files. Nothing is written to /etc or the repository, so every client needs
#   export SLURM_CONF=STATE_DIR/slurm.conf
# (`start` and `status` print that line). Jobs inherit it from the submitting shell (sbatch --export=ALL).
#
# Exit codes: 0 done; 1 a daemon failed (its log's tail is printed); 2 usage; 77 this machine cannot run the
# daemons at all (not root, or slurm-wlm/munge missing and apt cannot install them): one line says why.
# Accounting: no slurmdbd, so `sacct` does not work here (accounting_storage/none); finished jobs stay visible
# to `scontrol show job` for MinJobAge (1 h) and each one is logged to STATE_DIR/jobcomp.log (jobcomp/filetxt).
set -uo pipefail

CANNOT=77
cmd=${1:-}
STATE=${2:-${SLURM_LOCAL_STATE:-/tmp/matting-slurm}}
CTLD_PORT=${SLURM_LOCAL_PORT:-6817}          # slurmd listens on the next port
NODE=localhost                               # resolves everywhere; torchrun's MASTER_ADDR comes from it

die() { echo "local_cluster: $*" >&2; exit 1; }
cannot() { echo "local_cluster: cannot run SLURM daemons here: $*"; exit $CANNOT; }

pid_alive() { [ -f "$1" ] && kill -0 "$(cat "$1" 2>/dev/null)" 2>/dev/null; }

ensure_packages() {
    command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
        && command -v sbatch >/dev/null && return 0
    command -v apt-get >/dev/null || cannot "slurm-wlm/munge are not installed and there is no apt-get"
    echo "local_cluster: installing slurm-wlm and munge (apt)" >&2
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge; } \
        >"$STATE/apt.log" 2>&1 || cannot "apt-get install slurm-wlm munge failed (see $STATE/apt.log)"
    # the packages' init scripts may start daemons on the system paths; ours use their own socket and ports
}

write_config() {
    local cpus mem
    cpus=$(nproc --all)
    mem=$(awk '/MemTotal/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)   # under slurmd's own count
    mkdir -p "$STATE"/{munge,ctld,spool,log}
    chmod 700 "$STATE/munge"
    if [ ! -s "$STATE/munge/munge.key" ]; then
        (umask 077; head -c 1024 /dev/urandom >"$STATE/munge/munge.key")
    fi
    # No cgroups (containers often lack a writable cgroup tree): processes tracked by /proc, no task binding.
    cat >"$STATE/slurm.conf" <<EOF
# written by scripts/slurm/local_cluster.sh; state in $STATE
ClusterName=local
SlurmctldHost=$(hostname -s)(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$((CTLD_PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$STATE/munge/munge.socket
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/spool
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$STATE/jobcomp.log
MinJobAge=3600
DependencyParameters=kill_invalid_depend
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
SlurmdTimeout=60
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
}

log_tail() { echo "--- $1:" >&2; tail -n 15 "$1" >&2 2>/dev/null; }

start() {
    [ "$(id -u)" = 0 ] || cannot "needs root (slurmd runs jobs as their user; munged, apt)"
    mkdir -p "$STATE" || cannot "cannot create $STATE"
    if pid_alive "$STATE/munged.pid" && pid_alive "$STATE/slurmctld.pid" && pid_alive "$STATE/slurmd.pid" \
        && SLURM_CONF="$STATE/slurm.conf" scontrol ping >/dev/null 2>&1; then
        echo "local_cluster: already up"; echo "export SLURM_CONF=$STATE/slurm.conf"; return 0
    fi
    stop quiet                                 # a half-started cluster: start it again from a clean slate
    ensure_packages
    write_config
    export SLURM_CONF="$STATE/slurm.conf"
    munged --force --socket="$STATE/munge/munge.socket" --key-file="$STATE/munge/munge.key" \
        --pid-file="$STATE/munged.pid" --log-file="$STATE/log/munged.log" --seed-file="$STATE/munge/munged.seed" \
        || { log_tail "$STATE/log/munged.log"; die "munged did not start"; }
    # -c: a fresh start forgets earlier jobs (a throwaway cluster; nothing to recover)
    slurmctld -c -f "$SLURM_CONF" || { log_tail "$STATE/log/slurmctld.log"; die "slurmctld did not start"; }
    slurmd -c -f "$SLURM_CONF" -N "$NODE" || { log_tail "$STATE/log/slurmd.log"; die "slurmd did not start"; }
    local state="" i
    for i in $(seq 60); do                     # the node registers within seconds
        state=$(sinfo -h -n "$NODE" -o %T 2>/dev/null | head -1)
        case "$state" in idle*|mixed*|allocated*) break ;; esac
        sleep 1
    done
    case "$state" in
        idle*|mixed*|allocated*) ;;
        *) scontrol show node "$NODE" >&2 2>/dev/null
           log_tail "$STATE/log/slurmctld.log"; log_tail "$STATE/log/slurmd.log"
           die "node $NODE is '${state:-not registered}' after 60 s" ;;
    esac
    echo "local_cluster: up ($(nproc --all) CPUs, partition local, state in $STATE)"
    echo "export SLURM_CONF=$SLURM_CONF"
}

stop_pid() {   # TERM, then KILL after 10 s; only the pid our own pid file names
    local f=$1 pid i
    [ -f "$f" ] || return 0
    pid=$(cat "$f" 2>/dev/null)
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
        kill "$pid" 2>/dev/null
        for i in $(seq 20); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
        kill -0 "$pid" 2>/dev/null && kill -9 "$pid" 2>/dev/null
    fi
    rm -f "$f"
}

stop() {
    export SLURM_CONF="$STATE/slurm.conf"
    if pid_alive "$STATE/slurmctld.pid"; then  # cancel jobs first: their steps outlive slurmd otherwise
        local jobs i
        jobs=$(squeue -h -o %A 2>/dev/null)
        if [ -n "$jobs" ]; then
            # shellcheck disable=SC2086
            scancel $jobs 2>/dev/null
            for i in $(seq 30); do [ -z "$(squeue -h -o %A 2>/dev/null)" ] && break; sleep 1; done
        fi
    fi
    stop_pid "$STATE/slurmd.pid"
    stop_pid "$STATE/slurmctld.pid"
    stop_pid "$STATE/munged.pid"
    [ "${1:-}" = quiet ] || echo "local_cluster: stopped"
}

status() {
    local up=0 d
    for d in munged slurmctld slurmd; do
        if pid_alive "$STATE/$d.pid"; then echo "$d: running (pid $(cat "$STATE/$d.pid"))"
        else echo "$d: not running"; up=1; fi
    done
    [ $up = 0 ] && SLURM_CONF="$STATE/slurm.conf" sinfo -h -o "node %N: %T" 2>/dev/null
    echo "export SLURM_CONF=$STATE/slurm.conf"
    return $up
}

case "$cmd" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: $0 start|stop|status [STATE_DIR]" >&2; exit 2 ;;
esac
