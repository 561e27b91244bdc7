#!/usr/bin/env bash
# A real single-node SLURM cluster on this machine, to try and test launch/grid.py's slurm
# executor (tests/test_grid.py runs its SLURM tests once `sinfo` answers). For Debian/Ubuntu, as
# root; works in a container without systemd or cgroups: the daemons are started directly,
# processes are tracked through /proc (proctrack/linuxproc) and tasks are not confined.
#   bash launch/slurm_local.sh          # install if needed, configure, start, wait for the node
#   bash launch/slurm_local.sh --stop   # stop slurmd, slurmctld and munged (config stays)
# Running it again is fine: it keeps daemons that already run and reconfigures them.
# Then e.g.: python -m launch.grid launch experiments/grids/pusht_cpu_2x2.json --executor=slurm
set -euo pipefail

CONF_DIR=/etc/slurm
CONF=$CONF_DIR/slurm.conf
RUN_DIR=/run/slurm
LOG_DIR=/var/log/slurm
CTLD_PID=$RUN_DIR/slurmctld.pid
SLURMD_PID=$RUN_DIR/slurmd.pid
MUNGE_PID=/run/munge/munged.pid
HOST=$(hostname -s)

say() { echo "slurm_local: $*"; }
die() { echo "slurm_local: error: $*" >&2; exit 1; }
alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

stop_pidfile() {  # stop the one daemon whose id the pid file names, wait for it to exit
  local name=$1 pidfile=$2 pid
  if alive "$pidfile"; then
    pid=$(cat "$pidfile")
    kill "$pid"
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
    say "stopped $name (pid $pid)"
  fi
  rm -f "$pidfile"
}

[ "$(id -u)" = 0 ] || die "run as root (it installs packages and starts system daemons)"

if [ "${1:-}" = "--stop" ]; then
  stop_pidfile slurmd "$SLURMD_PID"
  stop_pidfile slurmctld "$CTLD_PID"
  stop_pidfile munged "$MUNGE_PID"
  exit 0
fi
[ $# -eq 0 ] || die "unknown argument $1 (usage: bash launch/slurm_local.sh [--stop])"

# ---------------------------------------------------------------- packages
if ! command -v sbatch >/dev/null || ! command -v slurmctld >/dev/null \
    || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge (apt)"
  export DEBIAN_FRONTEND=noninteractive
  # Package scripts must not try to start services: there may be no init system to ask.
  printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d.slurm_local
  chmod +x /usr/sbin/policy-rc.d.slurm_local
  had_policy=0
  [ -e /usr/sbin/policy-rc.d ] && had_policy=1
  [ $had_policy = 1 ] || cp /usr/sbin/policy-rc.d.slurm_local /usr/sbin/policy-rc.d
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null \
    || apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
  [ $had_policy = 1 ] || rm -f /usr/sbin/policy-rc.d
  rm -f /usr/sbin/policy-rc.d.slurm_local
fi
for tool in sbatch squeue sinfo scancel slurmctld slurmd munged; do
  command -v $tool >/dev/null || die "$tool is missing after the install"
done

# ---------------------------------------------------------------- munge (authentication)
id munge >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin munge
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
chown munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge
chmod 0700 /etc/munge /var/lib/munge /var/log/munge
chmod 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
  say "created /etc/munge/munge.key"
fi
chown munge:munge /etc/munge/munge.key
chmod 0400 /etc/munge/munge.key
if ! alive "$MUNGE_PID"; then
  runuser -u munge -- /usr/sbin/munged --pid-file="$MUNGE_PID"
  say "started munged"
fi
for _ in $(seq 25); do munge -n </dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.2; done
munge -n </dev/null | unmunge >/dev/null 2>&1 || die "munge does not answer (see /var/log/munge)"

# ---------------------------------------------------------------- slurm.conf
# What slurmd itself measures, so the node registers instead of being drained for "low" CPUs or
# memory; the CPU count is this process's (container cpuset), memory 95% of what slurmd sees.
CPUS=$(nproc)
MEM=$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -1)
[ -n "$MEM" ] || MEM=$(awk '/MemTotal/ {print int($2 / 1024)}' /proc/meminfo)
MEM=$((MEM * 95 / 100))
mkdir -p "$CONF_DIR" "$RUN_DIR" "$LOG_DIR" /var/spool/slurmctld /var/spool/slurmd
new_conf=$(cat <<EOF
# Written by launch/slurm_local.sh: one node (this host), no cgroups, no accounting.
ClusterName=dpjax-local
SlurmctldHost=$HOST(127.0.0.1)
AuthType=auth/munge
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
SlurmctldPort=6817
SlurmdPort=6818
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=$CTLD_PID
SlurmdPidFile=$SLURMD_PID
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
KillWait=30
MinJobAge=300
InactiveLimit=0
SlurmdTimeout=120
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$CPUS RealMemory=$MEM State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
)
changed=0
if [ ! -f "$CONF" ] || [ "$(cat "$CONF")" != "$new_conf" ]; then
  echo "$new_conf" > "$CONF"
  changed=1
  say "wrote $CONF ($HOST: $CPUS CPUs, $MEM MB)"
fi

# ---------------------------------------------------------------- daemons
if alive "$CTLD_PID"; then
  [ $changed = 0 ] || scontrol reconfigure
else
  slurmctld
  say "started slurmctld"
fi
for _ in $(seq 50); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.2; done
scontrol ping | grep -q UP || die "slurmctld does not answer (see $LOG_DIR/slurmctld.log)"
if ! alive "$SLURMD_PID"; then
  slurmd
  say "started slurmd"
fi

state=""
for _ in $(seq 60); do
  state=$(sinfo -h -n "$HOST" -o %T 2>/dev/null | head -1 || true)
  case $state in
    idle|mixed|allocated|completing) break ;;
    down*|drain*|drng*) scontrol update nodename="$HOST" state=resume 2>/dev/null || true ;;
  esac
  sleep 1
done
case $state in
  idle|mixed|allocated|completing) ;;
  *) die "node $HOST is '${state:-unknown}' (see $LOG_DIR/slurmd.log and scontrol show node)" ;;
esac
say "ready: node $HOST $state ($CPUS CPUs, $MEM MB), partition debug; $(sbatch --version)"
say "stop with: bash launch/slurm_local.sh --stop"
