#!/usr/bin/env bash
# A single-node Slurm cluster on this machine, for trying guard slurm and for its test
# (Debian's slurm-wlm and munge; run as root). Everything lives under DIR: its own munge
# key and socket, slurm.conf, state, spool, logs and PID files; nothing in /etc is touched.
#
#   bash scripts/slurm_local.sh start DIR    # prints: export SLURM_CONF=DIR/slurm.conf
#   bash scripts/slurm_local.sh stop DIR     # stops the daemons it started (by PID)
#
# Ports: SLURM_LOCAL_PORT (default 16817) for slurmctld and the next one for slurmd.
set -euo pipefail

cmd=${1:-}
dir=${2:-}
if [ -z "$cmd" ] || [ -z "$dir" ]; then
  echo "usage: $0 start|stop DIR" >&2
  exit 2
fi

# A process that exists and is not a zombie (daemons whose parent never reaps them stay as
# zombies after they exit, and kill -0 still succeeds on those).
alive() { [ -r "/proc/$1/stat" ] && [ "$(awk '{print $3}' "/proc/$1/stat" 2>/dev/null)" != Z ]; }

stop() {
  for pidfile in "$dir/slurmd.pid" "$dir/slurmctld.pid" "$dir/munged.pid"; do
    [ -f "$pidfile" ] || continue
    pid=$(cat "$pidfile")
    if kill "$pid" 2>/dev/null; then
      for _ in $(seq 50); do alive "$pid" || break; sleep 0.1; done
      if alive "$pid"; then kill -9 "$pid" 2>/dev/null || true; fi
    fi
    rm -f "$pidfile"
  done
}

if [ "$cmd" = stop ]; then
  stop
  exit 0
fi
if [ "$cmd" != start ]; then
  echo "$0: unknown command '$cmd' (expected start or stop)" >&2
  exit 2
fi

for prog in munged mungekey slurmctld slurmd sbatch; do
  command -v "$prog" >/dev/null || { echo "$0: $prog not found (apt-get install slurm-wlm munge)" >&2; exit 3; }
done
if [ "$(id -u)" -ne 0 ]; then
  echo "$0: needs root (SlurmUser=root, munged --force)" >&2
  exit 3
fi

mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
mkdir -p "$dir/state" "$dir/spool"
chmod 711 "$dir"  # munged's socket must be reachable, its folder not writable by others
port=${SLURM_LOCAL_PORT:-16817}
host=$(hostname -s)
cpus=$(nproc)
mem=$(awk '/MemTotal/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)

[ -f "$dir/munge.key" ] || mungekey --create --keyfile="$dir/munge.key" --bits=1024
chmod 600 "$dir/munge.key"
munged --force --socket="$dir/munge.sock" --key-file="$dir/munge.key" --log-file="$dir/munged.log" \
  --pid-file="$dir/munged.pid" --seed-file="$dir/munged.seed"

cat > "$dir/slurm.conf" <<EOF
# guard: a single-node cluster under $dir (scripts/slurm_local.sh)
ClusterName=guardlocal
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge.sock
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
SlurmctldPort=$port
SlurmdPort=$((port + 1))
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MinJobAge=3600
KillWait=10
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF

export SLURM_CONF="$dir/slurm.conf"
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 100); do
  if sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
    echo "export SLURM_CONF=$SLURM_CONF"
    exit 0
  fi
  sleep 0.2
done
echo "$0: the node did not come up; logs in $dir (slurmctld.log, slurmd.log)" >&2
stop
exit 1
