#!/usr/bin/env bash
# A real one-node Slurm cluster on this machine, for the tests marked `slurm` (and for trying the grid's
# Slurm executor): munge, slurmctld and slurmd started by hand (no systemd), Debian's slurm-wlm.
#
#   sudo bash scripts/slurm-local.sh start     # install if missing, configure, start, wait for `sinfo` idle
#   sudo bash scripts/slurm-local.sh status    # the daemons and `sinfo`
#   sudo bash scripts/slurm-local.sh stop      # stop the three daemons
#
# Runs as root (it writes /etc/munge, /etc/slurm and runs slurmd). Idempotent: `start` on a running
# cluster only checks it. The node has SLURM_LOCAL_CPUS CPUs (default 2) and 90% of the machine's memory;
# the partition is `debug`. KillWait is 5 s (SIGTERM -> SIGKILL on scancel and time limits) so that the
# tests see a cancelled job end quickly. PropagatePrioProcess=1: a job runs at the nice value of the
# sbatch/srun that submitted it (`nice -n 19 robot-dift grid --executor slurm` keeps its jobs at nice 19,
# as the local executor's children are), not at slurmd's. A slurm.conf this script did not write is
# never overwritten.
set -euo pipefail

CONF=/etc/slurm/slurm.conf
MARK="# written by robot-dift scripts/slurm-local.sh"
LOGDIR=/var/log/slurm
CPUS=${SLURM_LOCAL_CPUS:-2}

die() { echo "slurm-local: $*" >&2; exit 1; }
say() { echo "slurm-local: $*"; }

need_root() { [ "$(id -u)" = 0 ] || die "run as root (it writes /etc/slurm and starts slurmd): sudo bash $0 $*"; }

install() {
  if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
     && command -v sinfo >/dev/null; then
    return
  fi
  command -v apt-get >/dev/null || die "slurmctld/slurmd/munged are missing and there is no apt-get: install \
Slurm (slurm-wlm) and munge with your package manager"
  say "installing slurm-wlm and munge (apt)"
  export DEBIAN_FRONTEND=noninteractive
  if ! apt-get install -y --no-install-recommends slurm-wlm munge >/dev/null 2>&1; then
    apt-get update >/dev/null
    apt-get install -y --no-install-recommends slurm-wlm munge >/dev/null
  fi
}

# each daemon's pid file: stop and status act on those processes only
pidfile() {
  case "$1" in
    munged) echo /run/munge/munged.pid ;;
    slurmctld) echo /run/slurmctld.pid ;;
    slurmd) echo /run/slurmd.pid ;;
  esac
}

pid_of() {
  local f
  f=$(pidfile "$1")
  [ -s "$f" ] || return 1
  local pid
  pid=$(cat "$f")
  [ -d "/proc/$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$1" ] && echo "$pid"
}

running() { pid_of "$1" >/dev/null; }

configure() {
  local host mem
  host=$(hostname -s)
  mem=$(awk '/^MemTotal:/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)
  mkdir -p /etc/munge /run/munge /var/lib/munge /var/log/munge /etc/slurm \
    /var/spool/slurmctld /var/spool/slurmd "$LOGDIR"
  if [ ! -s /etc/munge/munge.key ]; then
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
  fi
  chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge
  chmod 700 /etc/munge
  chmod 400 /etc/munge/munge.key
  if [ -e "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
    die "$CONF exists and was not written by this script; not touching it (move it away to use this script)"
  fi
  local tmp="$CONF.tmp.$$"
  cat >"$tmp" <<EOF
$MARK
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
JobAcctGatherType=jobacct_gather/none
ReturnToService=2
KillWait=5
PropagatePrioProcess=1
MinJobAge=600
SchedulerParameters=defer_batch=0
MessageTimeout=20
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOGDIR/slurmctld.log
SlurmdLogFile=$LOGDIR/slurmd.log
NodeName=$host CPUs=$CPUS RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
  mv "$tmp" "$CONF"
}

wait_idle() {
  local host
  host=$(hostname -s)
  for _ in $(seq 1 60); do
    state=$(sinfo -h -n "$host" -o %T 2>/dev/null || true)
    case "$state" in
      idle*|mixed*|allocated*) say "node $host is $state"; return 0 ;;
      drain*|down*) scontrol update nodename="$host" state=resume >/dev/null 2>&1 || true ;;
    esac
    sleep 1
  done
  sinfo -N -l >&2 || true
  tail -n 20 "$LOGDIR/slurmctld.log" "$LOGDIR/slurmd.log" >&2 || true
  die "node $host did not become idle within 60 s (logs above, in $LOGDIR)"
}

start() {
  need_root start
  install
  if running slurmctld && running slurmd && running munged; then
    say "already running"
    wait_idle
    return
  fi
  configure
  running munged || runuser -u munge -- /usr/sbin/munged
  running slurmctld || /usr/sbin/slurmctld
  running slurmd || /usr/sbin/slurmd
  wait_idle
}

stop_one() {
  local name=$1 pid
  pid=$(pid_of "$name") || return 0
  kill -TERM "$pid" 2>/dev/null || true
  for _ in $(seq 1 20); do
    [ -d "/proc/$pid" ] || return 0
    sleep 0.5
  done
  kill -KILL "$pid" 2>/dev/null || true
}

stop() {
  need_root stop
  stop_one slurmd
  stop_one slurmctld
  stop_one munged
  say "stopped"
}

status() {
  local rc=0 name
  for name in munged slurmctld slurmd; do
    if running "$name"; then say "$name running (pid $(pid_of "$name"))"; else say "$name not running"; rc=1; fi
  done
  [ $rc = 0 ] && sinfo
  return $rc
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) die "usage: $0 start|stop|status" ;;
esac
