#!/usr/bin/env bash
# A single-node Slurm on this machine, for testing `ssp experiment --emit slurm` for real.
#
#   bash scripts/slurm-local.sh start     # installs slurm-wlm + munge if missing (Debian, root),
#                                         # starts munged, slurmctld and slurmd
#   eval "$(bash scripts/slurm-local.sh env)"   # SLURM_CONF for sbatch / squeue / sinfo
#   bash scripts/slurm-local.sh stop      # cancels the jobs, stops the daemons it started
#
# One node (this machine: its CPUs and memory), one partition `local` (the default), no
# accounting, processes tracked by /proc (no cgroups: it runs in containers). Everything it
# writes is under $SSP_SLURM_DIR (default /tmp/ssp-slurm): slurm.conf, state, spool, logs,
# pid files. The daemons run as root (SlurmUser=root), which a single-user test node allows.
set -euo pipefail

DIR="${SSP_SLURM_DIR:-/tmp/ssp-slurm}"
CONF="$DIR/slurm.conf"
NODE="$(hostname -s)"

need_root() {
    if [ "$(id -u)" != 0 ]; then
        echo "slurm-local.sh: $1 needs root (daemons and the Debian packages)" >&2
        exit 1
    fi
}

install_packages() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null \
        && command -v sbatch >/dev/null && command -v munged >/dev/null; then
        return
    fi
    need_root "installing slurm-wlm and munge"
    echo "installing Debian's slurm-wlm and munge ..." >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y --no-install-recommends slurm-wlm munge >/dev/null \
        || { apt-get update >/dev/null && apt-get install -y --no-install-recommends slurm-wlm munge >/dev/null; }
}

write_conf() {
    mkdir -p "$DIR/state" "$DIR/spool" "$DIR/log"
    local cpus mem_mb
    cpus="$(nproc)"
    # RealMemory in MB, a little under the total so that slurmd's own check passes.
    mem_mb="$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.95 }' /proc/meminfo)"
    cat > "$CONF" <<EOF
# Written by scripts/slurm-local.sh: a single-node test cluster.
ClusterName=ssp-local
SlurmctldHost=$NODE
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
MinJobAge=300
KillWait=10
NodeName=$NODE CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=local Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
}

running() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

start() {
    install_packages
    need_root "start"
    write_conf
    # munge: its key comes with the Debian package; munged refuses root, so it runs as munge.
    if ! pgrep -x munged >/dev/null; then
        mkdir -p /run/munge && chown munge:munge /run/munge
        runuser -u munge -- /usr/sbin/munged
        echo "started munged" >&2
    fi
    if ! running "$DIR/slurmctld.pid"; then
        slurmctld -f "$CONF"
        echo "started slurmctld ($CONF)" >&2
    fi
    if ! running "$DIR/slurmd.pid"; then
        slurmd -f "$CONF"
        echo "started slurmd on node $NODE" >&2
    fi
    export SLURM_CONF="$CONF"
    for _ in $(seq 1 60); do
        state="$(sinfo -h -N -o '%T' 2>/dev/null | head -n 1 || true)"
        case "$state" in
            idle*|mixed*|alloc*)
                echo "slurm is up: node $NODE ($state), partition local; export SLURM_CONF=$CONF" >&2
                return ;;
        esac
        sleep 1
    done
    echo "slurm-local.sh: the node did not come up (state '${state:-none}'); logs in $DIR/log" >&2
    exit 1
}

stop() {
    export SLURM_CONF="$CONF"
    if [ -f "$CONF" ] && command -v scancel >/dev/null; then
        scancel --user="$(id -un)" 2>/dev/null || true
    fi
    for d in slurmd slurmctld; do
        if running "$DIR/$d.pid"; then
            pid="$(cat "$DIR/$d.pid")"
            kill "$pid"
            # Wait for it to exit (a few seconds at most) before stopping munged below.
            for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
            echo "stopped $d" >&2
        fi
    done
    # munged only when this script's node was the reason it runs (no other slurm.conf in use).
    if [ -f "$CONF" ] && pgrep -x munged >/dev/null && ! pgrep -x slurmctld >/dev/null; then
        pkill -x munged && echo "stopped munged" >&2 || true
    fi
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    env) echo "export SLURM_CONF=$CONF" ;;
    *) echo "usage: bash scripts/slurm-local.sh start|stop|env" >&2; exit 2 ;;
esac
