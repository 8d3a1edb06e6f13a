#!/usr/bin/env bash
# scripts/local-slurm.sh start|stop|status — a one-node Slurm cluster on this machine, for
# groundlab's Slurm tests and for trying `coordinator sweep --backend slurm` without a real
# cluster. Debian/Ubuntu, as root, no systemd needed: installs munge + Slurm from the
# distribution, writes /etc/slurm/slurm.conf (the path Debian's clients read), starts munged,
# slurmctld and slurmd in the background and waits until the node takes jobs.
#
# Knobs: GROUNDLAB_SLURM_STATE (state and logs, default /tmp/groundlab-slurm),
#        GROUNDLAB_SLURM_CPUS (CPUs the node offers, default: nproc).
# No accounting database: the coordinator then reads how tasks ended from `scontrol`.
set -euo pipefail

STATE="${GROUNDLAB_SLURM_STATE:-/tmp/groundlab-slurm}"
CPUS="${GROUNDLAB_SLURM_CPUS:-$(nproc)}"
CONF=/etc/slurm/slurm.conf
say() { echo "[local-slurm] $*" >&2; }
running() { [[ -s "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

stop_one() {  # stop_one PIDFILE: TERM, wait up to 10 s, then KILL
  local pf=$1 pid
  running "$pf" || { rm -f "$pf"; return 0; }
  pid=$(cat "$pf")
  kill "$pid" 2>/dev/null || true
  for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  kill -9 "$pid" 2>/dev/null || true
  rm -f "$pf"
  say "stopped pid $pid ($pf)"
}

node_state() { sinfo --noheader --Node --format=%t 2>/dev/null | head -1 || true; }

start() {
  local missing=()
  for p in munged:munge slurmctld:slurmctld slurmd:slurmd sbatch:slurm-client; do
    command -v "${p%%:*}" >/dev/null 2>&1 || missing+=("${p##*:}")
  done
  if ((${#missing[@]})); then
    say "installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    # Without an init system the packages' own service starts fail; we start the daemons.
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi

  mkdir -p "$STATE"/{run,log,spool/ctld,spool/d} /etc/slurm
  install -d -o munge -g munge -m 0755 /run/munge
  install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge /var/log/munge
  if [[ ! -s /etc/munge/munge.key ]]; then
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    chown munge:munge /etc/munge/munge.key
    chmod 0400 /etc/munge/munge.key
  fi

  local mem
  mem=$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -1)
  mem=$(( ${mem:-2048} * 9 / 10 ))
  local conf
  conf=$(cat <<EOF
# Written by groundlab's scripts/local-slurm.sh: one node on loopback.
ClusterName=groundlab-local
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$STATE/log/jobcomp.log
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MinJobAge=3600
MaxArraySize=100001
MaxJobCount=200000
StateSaveLocation=$STATE/spool/ctld
SlurmdSpoolDir=$STATE/spool/d
SlurmctldPidFile=$STATE/run/slurmctld.pid
SlurmdPidFile=$STATE/run/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
KillWait=10
Waittime=0
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$CPUS RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
)
  local changed=0
  if [[ ! -f "$CONF" ]] || [[ "$(cat "$CONF")" != "$conf" ]]; then
    printf '%s\n' "$conf" > "$CONF"
    changed=1
    say "wrote $CONF"
  fi

  local munge_ok='munge -n </dev/null 2>/dev/null | unmunge >/dev/null 2>&1'
  if ! eval "$munge_ok"; then
    rm -f /run/munge/munged.pid
    runuser -u munge -- /usr/sbin/munged --pid-file=/run/munge/munged.pid
    for _ in $(seq 50); do eval "$munge_ok" && break; sleep 0.1; done
    eval "$munge_ok" || { say "munged did not start (see /var/log/munge/munged.log)"; exit 1; }
    say "munged up"
  fi

  if ((changed)); then  # the daemons read slurm.conf once, at start
    stop_one "$STATE/run/slurmd.pid"
    stop_one "$STATE/run/slurmctld.pid"
  fi
  if ! running "$STATE/run/slurmctld.pid"; then
    /usr/sbin/slurmctld
    for _ in $(seq 100); do scontrol ping 2>/dev/null | grep -q 'is UP' && break; sleep 0.2; done
    scontrol ping | grep -q 'is UP' || { say "slurmctld did not start (see $STATE/log/slurmctld.log)"; exit 1; }
    say "slurmctld up"
  fi
  if ! running "$STATE/run/slurmd.pid"; then
    /usr/sbin/slurmd -N localhost
    say "slurmd started"
  fi

  local st=""
  for _ in $(seq 120); do
    st=$(node_state)
    case "$st" in
      idle|mix|alloc) say "node localhost is $st"; return 0 ;;
      down*|drain*|drng*|fail*) scontrol update NodeName=localhost State=RESUME 2>/dev/null || true ;;
    esac
    sleep 0.5
  done
  say "node state '$st' after 60 s (see $STATE/log/slurmd.log)"
  exit 1
}

stop() {
  stop_one "$STATE/run/slurmd.pid"
  stop_one "$STATE/run/slurmctld.pid"
  stop_one /run/munge/munged.pid
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) sinfo; squeue ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
