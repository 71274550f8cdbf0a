#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for testing `rlatte sweep --slurm`
# against the real scheduler: this host is both controller and compute node.
#
#   scripts/slurm/one_node_cluster.sh start DIR   # install (apt, as root) and start; prints `export SLURM_CONF=...`
#   scripts/slurm/one_node_cluster.sh stop DIR    # stop the daemons it started (by their pids)
#
# SLURM_TEST_PORTS="CTLD SLURMD" picks the two TCP ports [default: 16817 16818].
#
# Everything it writes lives under DIR (configuration, munge key and socket,
# state, spool, logs): nothing in /etc is changed, no systemd unit is started,
# and `stop` kills only the pids recorded in DIR. Installing Debian's
# slurm-wlm and munge packages is the one change outside DIR (skipped when
# they are already installed).
set -euo pipefail

cmd=${1:?usage: $0 start|stop DIR}
dir=${2:?usage: $0 start|stop DIR}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)

stop() {
    for name in slurmd slurmctld munged; do
        pidfile="$dir/$name.pid"
        if [[ -s $pidfile ]]; then
            pid=$(cat "$pidfile")
            if kill -0 "$pid" 2>/dev/null; then
                kill "$pid" 2>/dev/null || true
                for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
                kill -9 "$pid" 2>/dev/null || true
            fi
            rm -f "$pidfile"
        fi
    done
}

if [[ $cmd == stop ]]; then
    stop
    echo "one-node slurm: stopped (state left in $dir)"
    exit 0
fi
[[ $cmd == start ]] || { echo "usage: $0 start|stop DIR" >&2; exit 2; }

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    if [[ $(id -u) != 0 ]]; then
        echo "slurm-wlm and munge are not installed, and installing them needs root" >&2
        exit 1
    fi
    install() { DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends slurm-wlm munge; }
    # a machine whose package lists are stale or missing needs an update first
    { install || { apt-get update && install; }; } >"$dir/apt.log" 2>&1 \
        || { tail -20 "$dir/apt.log" >&2; exit 1; }
fi
if [[ $(id -u) != 0 ]]; then
    echo "the daemons run as root here (SlurmUser=root); run this as root" >&2
    exit 1
fi

stop
read -r ctld_port slurmd_port <<<"${SLURM_TEST_PORTS:-16817 16818}"
host=$(hostname -s)
cpus=$(nproc)
mem_mb=$(awk '/MemTotal/ {print int($2 / 1024 * 0.8)}' /proc/meminfo)
mkdir -p "$dir/state" "$dir/spool" "$dir/log"

# munge: our own key and socket
if [[ ! -s $dir/munge.key ]]; then
    (umask 077; head -c 1024 /dev/urandom >"$dir/munge.key")
fi
chmod 0400 "$dir/munge.key"
rm -f "$dir/munge.socket"*
munged --force --key-file="$dir/munge.key" --socket="$dir/munge.socket" \
    --pid-file="$dir/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munged.seed"

cat >"$dir/slurm.conf" <<EOF
# one-node test cluster written by scripts/slurm/one_node_cluster.sh
ClusterName=rlatte-test
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
# cred_expire: a requeued job waits this long (Slurm's default: 120 s) so the
# node has forgotten the earlier instance's revoked credential
AuthInfo=socket=$dir/munge.socket,cred_expire=10
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobRequeue=1
KillWait=30
MinJobAge=3600
SchedulerParameters=bf_interval=1
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF=$dir/slurm.conf
# the daemons write their own pid files (SlurmctldPidFile, SlurmdPidFile)
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"

for _ in $(seq 100); do
    if sinfo -h -o %T 2>/dev/null | grep -qx idle; then
        echo "export SLURM_CONF=$SLURM_CONF"
        exit 0
    fi
    sleep 0.2
done
echo "one-node slurm did not come up; logs in $dir/log:" >&2
tail -5 "$dir/log/slurmctld.log" "$dir/log/slurmd.log" >&2 || true
stop
exit 1
