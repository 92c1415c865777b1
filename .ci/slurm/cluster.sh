#!/usr/bin/env bash
# A one-node Slurm cluster on loopback for truthsim's CI (Debian, root, no systemd needed).
#
#   .ci/slurm/cluster.sh start    install slurm-wlm + munge if missing, write a private munge key and
#                                 slurm.conf into a new temporary state directory, start munged,
#                                 slurmctld and slurmd, wait until the node is idle
#   .ci/slurm/cluster.sh status   exit 0 when all three daemons are up (prints sinfo), 3 otherwise
#   .ci/slurm/cluster.sh stop     cancel the cluster's jobs, stop slurmd, slurmctld, munged by PID
#
# Clients talk to the cluster after `. "${TMPDIR:-/tmp}/truthsim-slurm/env"` (it exports SLURM_CONF
# and TRUTHSIM_SLURM_STATE); `start` prints that path last.
#
# Nothing outside the state directory and the home below is written, apart from the apt install:
# no /etc/slurm (every Slurm command, daemon and job honours SLURM_CONF), no /etc/munge and no
# /run/munge (munged gets its own key, socket, pid, log and seed files; slurm.conf points the
# auth/munge and cred/munge plugins at that socket with AuthInfo). A system munged or Slurm, if
# any, is neither used nor disturbed.
#
# Exit codes: 0 ok; 77 not root (the test suite skips on 77); 1 failure (with the daemons' logs);
# 2 usage; 3 (status) not running.
#
# Environment:
#   TRUTHSIM_SLURM_HOME     well-known directory holding env, lock and apt.log
#                           (default ${TMPDIR:-/tmp}/truthsim-slurm)
#   TRUTHSIM_SLURM_TIMEOUT  seconds to wait for the node to become idle (default 60)
#   TRUTHSIM_SLURM_PORT     slurmctld's port; slurmd uses the next one (default 6817)
#   TRUTHSIM_SLURM_KEEP=1   `stop` keeps the state directory (logs) instead of deleting it
#
# What fails on machines like this one (see docs/distributed.md): proctrack/cgroup (no freezer
# cgroup, the node drains), auth/slurm (Slurm 23.11+ only; Debian 12 ships 22.05), systemd units
# (no systemd: package installs cannot start services), munged without a run directory it owns,
# and stopping munged before slurmd (slurmd then hangs on the dead socket).
set -euo pipefail

HOME_DIR=${TRUTHSIM_SLURM_HOME:-${TMPDIR:-/tmp}/truthsim-slurm}
ENV_FILE=$HOME_DIR/env
TIMEOUT=${TRUTHSIM_SLURM_TIMEOUT:-60}
CTLD_PORT=${TRUTHSIM_SLURM_PORT:-6817}
SLURMD_PORT=$((CTLD_PORT + 1))
DAEMONS=(munged slurmctld slurmd) # start order; stop order is the reverse

say() { printf 'cluster.sh: %s\n' "$*"; }
die() { printf 'cluster.sh: error: %s\n' "$*" >&2; exit 1; }
now() { printf '%s' "$EPOCHREALTIME"; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# The state directory of the running (or last started) cluster, from the env file.
state_dir() {
  [[ -f $ENV_FILE ]] || return 1
  local s
  s=$(sed -n 's/^export TRUTHSIM_SLURM_STATE=//p' "$ENV_FILE")
  s=${s#\'}; s=${s%\'}
  [[ -n $s && -d $s ]] || return 1
  printf '%s\n' "$s"
}

# alive STATE NAME: the recorded PID is a live NAME process. The state comes from ps, not kill -0:
# PID 1 on these machines reaps exited children late, and a zombie answers kill -0. The command
# name is checked too, so a recycled PID is never taken for (or signalled as) a daemon.
alive() {
  local pid stat comm
  pid=$(cat "$1/run/$2.pid" 2>/dev/null) || return 1
  [[ $pid =~ ^[0-9]+$ ]] || return 1
  read -r stat comm < <(ps -o stat=,comm= -p "$pid" 2>/dev/null) || return 1
  [[ $stat != Z* && $comm == "$2" ]]
}

# The daemons' logs, for a failure message.
show_logs() {
  local f
  for f in "$1"/log/*; do
    [[ -s $f ]] || continue
    printf -- '--- %s (last 15 lines)\n' "$f" >&2
    tail -n 15 "$f" >&2
  done
}

install_packages() {
  local missing=() c
  for c in slurmctld slurmd sbatch squeue sinfo scancel scontrol munged munge unmunge; do
    command -v "$c" >/dev/null 2>&1 || missing+=("$c")
  done
  ((${#missing[@]} == 0)) && return 0
  say "installing slurm-wlm and munge (missing: ${missing[*]})"
  local t0 log=$HOME_DIR/apt.log
  t0=$(now)
  local apt=(apt-get -q -y -o Dpkg::Options::=--force-confdef -o Dpkg::Options::=--force-confold)
  export DEBIAN_FRONTEND=noninteractive
  # Try the package lists already on the machine first; refresh them only if that fails.
  if ! "${apt[@]}" install --no-install-recommends slurm-wlm munge >"$log" 2>&1; then
    { "${apt[@]}" update && "${apt[@]}" install --no-install-recommends slurm-wlm munge; } >>"$log" 2>&1 ||
      { tail -n 20 "$log" >&2; die "apt-get could not install slurm-wlm and munge (log: $log)"; }
  fi
  for c in "${missing[@]}"; do
    command -v "$c" >/dev/null 2>&1 || die "installed slurm-wlm and munge, but $c is still missing"
  done
  say "installed in $(elapsed "$t0") s"
}

# port_in_use PORT: something accepts connections on 127.0.0.1:PORT.
port_in_use() { timeout 2 bash -c "exec 3<>/dev/tcp/127.0.0.1/$1" 2>/dev/null; }

# launch STATE NAME CMD...: start a daemon in the foreground of its own session (setsid; stdin from
# /dev/null, output to a file, so it holds no pipe of the caller's open) and record its PID. The
# command must exec the daemon itself (no forking wrapper), so that $! is the daemon's PID.
launch() {
  local s=$1 name=$2
  shift 2
  # 9>&-: the daemon must not inherit the lock of this script (munged would hold it for ever).
  setsid "$@" </dev/null >>"$s/log/$name.out" 2>&1 9>&- &
  echo $! >"$s/run/$name.pid"
}

# wait_for SECONDS CMD...: poll CMD every 0.2 s until it succeeds; fail after SECONDS.
wait_for() {
  local limit=$1 i
  shift
  for ((i = 0; i < limit * 5; i++)); do
    "$@" && return 0
    sleep 0.2
  done
  return 1
}

node_idle() { [[ $(sinfo -h -N -o %T 2>/dev/null) == idle ]]; }

start() {
  if ((EUID != 0)); then
    echo "cluster.sh: slurm tests need root (slurmd and munged run as root/munge); skipping" >&2
    exit 77
  fi
  mkdir -p "$HOME_DIR"
  exec 9>"$HOME_DIR/lock"
  flock -w 300 9 || die "another cluster.sh holds $HOME_DIR/lock"

  local s
  if s=$(state_dir) && alive "$s" munged && alive "$s" slurmctld && alive "$s" slurmd; then
    say "already running (state $s)"
    say "env: $ENV_FILE"
    return 0
  fi
  if s=$(state_dir); then
    say "a previous cluster is half up or stale (state $s): stopping what is left of it"
    stop_cluster "$s"
  fi

  install_packages
  id munge >/dev/null 2>&1 || die "the munge package did not create the munge user"
  command -v setpriv >/dev/null 2>&1 || die "setpriv (util-linux) is needed to run munged as munge"
  for p in "$CTLD_PORT" "$SLURMD_PORT"; do
    port_in_use "$p" && die "port $p on 127.0.0.1 is in use (another Slurm?): set TRUTHSIM_SLURM_PORT"
  done

  s=$(mktemp -d "${TMPDIR:-/tmp}/truthsim-slurm.XXXXXX")
  # munged (user munge) must traverse the state directory to reach its own files.
  chmod 755 "$s"
  mkdir -p "$s"/{run,log,ctld,spool}
  # munge's own directory: owned by munge, not writable by anyone else (munged checks the key's and
  # the socket's directories and refuses group/world-writable ones). A private 1 KiB key.
  install -d -o munge -g munge -m 755 "$s/munge"
  dd if=/dev/urandom of="$s/munge/munge.key" bs=1024 count=1 status=none
  chown munge:munge "$s/munge/munge.key"
  chmod 400 "$s/munge/munge.key"
  local sock=$s/munge/munge.socket
  local host node
  host=$(hostname -s)
  # The node line as slurmd sees the hardware (CPUs, cores, RealMemory: without it the node
  # reports 1 MB and any --mem fails); the name must be `hostname -s` for slurmd to find itself.
  node=$(slurmd -C | head -n 1)
  [[ $node == NodeName=* ]] || die "unexpected output of slurmd -C: $node"
  node="NodeName=$host ${node#NodeName=* }"

  cat >"$s/slurm.conf" <<EOF
# Written by truthsim's .ci/slurm/cluster.sh: one node on loopback, state in $s.
ClusterName=truthsim-ci
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
# munge on a private socket (AuthInfo is read by both auth/munge and cred/munge).
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$sock
# linuxproc tracks a job's processes by parentage: proctrack/cgroup needs a freezer cgroup that
# these machines lack (the node drains). No task binding, no accounting (poll squeue, not sacct).
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
# Schedule as soon as a job is submitted or ends (the default batches submissions for a while,
# and rate-limits the scheduler: a 4-task array of 3 s sleeps on one 2-CPU node took 8.9 s with
# batch_sched_delay=0 alone, 7.5 s with sched_min_interval=0 too; the 1 s left between a task's
# end and the next one's start is slurmctld's background cycle).
SchedulerParameters=batch_sched_delay=0,sched_min_interval=0
# scancel: SIGKILL 5 s after SIGTERM instead of 30 s.
KillWait=5
# Finished jobs stay visible to scontrol for 10 min (there is no accounting database).
MinJobAge=600
SlurmctldDebug=info
SlurmdDebug=info
StateSaveLocation=$s/ctld
SlurmdSpoolDir=$s/spool
SlurmctldPidFile=$s/run/slurmctld.pidfile
SlurmdPidFile=$s/run/slurmd.pidfile
SlurmctldLogFile=$s/log/slurmctld.log
SlurmdLogFile=$s/log/slurmd.log
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF

  cat >"$ENV_FILE.new" <<EOF
# Written by truthsim's .ci/slurm/cluster.sh start; source it to use the local test cluster.
export SLURM_CONF=$(printf %q "$s/slurm.conf")
export TRUTHSIM_SLURM_STATE=$(printf %q "$s")
EOF
  mv -f "$ENV_FILE.new" "$ENV_FILE"
  export SLURM_CONF=$s/slurm.conf

  local t0
  t0=$(now)
  # munged in the foreground (-F), exec'd as munge by setpriv (which does not fork).
  launch "$s" munged setpriv --reuid=munge --regid=munge --init-groups -- \
    munged -F --key-file="$s/munge/munge.key" --socket="$sock" \
    --pid-file="$s/munge/munged.pid" --log-file="$s/munge/munged.log" --seed-file="$s/munge/munged.seed"
  if ! wait_for 15 bash -c 'munge -S "$1" -n 2>/dev/null | unmunge -S "$1" >/dev/null 2>&1' _ "$sock"; then
    show_logs "$s"
    tail -n 15 "$s/munge/munged.log" >&2 2>/dev/null || true
    stop_cluster "$s"
    die "munged did not answer on $sock within 15 s"
  fi
  # -D: in the foreground, so $! is the daemon's own PID; -i: ignore any saved state.
  launch "$s" slurmctld slurmctld -D -i -f "$s/slurm.conf"
  launch "$s" slurmd slurmd -D -f "$s/slurm.conf"
  if ! wait_for "$TIMEOUT" node_idle; then
    {
      echo "cluster.sh: error: node $host not idle after ${TIMEOUT}s"
      sinfo -N -l || true
      scontrol show node "$host" 2>/dev/null | grep -Ei 'state|reason' || true
    } >&2
    show_logs "$s"
    stop_cluster "$s"
    exit 1
  fi
  local d
  for d in "${DAEMONS[@]}"; do
    alive "$s" "$d" || { show_logs "$s"; stop_cluster "$s"; die "$d exited during start"; }
  done
  say "node $host idle $(elapsed "$t0") s after starting the daemons"
  sinfo
  say "state: $s"
  say "env: $ENV_FILE"
}

# stop_daemon STATE NAME: SIGTERM, wait up to 30 s for the process to be gone, then SIGKILL.
stop_daemon() {
  local s=$1 d=$2 pid i
  [[ -f $s/run/$d.pid ]] || return 0
  pid=$(cat "$s/run/$d.pid")
  if alive "$s" "$d"; then
    kill -TERM "$pid" 2>/dev/null || true
    for ((i = 0; i < 150; i++)); do
      alive "$s" "$d" || break
      sleep 0.2
    done
    if alive "$s" "$d"; then
      echo "cluster.sh: $d (PID $pid) ignored SIGTERM for 30 s: SIGKILL" >&2
      kill -KILL "$pid" 2>/dev/null || true
      for ((i = 0; i < 25; i++)); do
        alive "$s" "$d" || break
        sleep 0.2
      done
      alive "$s" "$d" && die "$d (PID $pid) is still there after SIGKILL"
    fi
    say "stopped $d (PID $pid)"
  fi
  rm -f "$s/run/$d.pid"
}

stop_cluster() {
  local s=$1
  export SLURM_CONF=$s/slurm.conf
  # Jobs first: slurmstepd outlives slurmd by design, so a job left running would keep its
  # processes after the daemons are gone. Every job on this private cluster belongs to it.
  if alive "$s" slurmctld && alive "$s" munged; then
    local jobs
    jobs=$(squeue -h -o %A 2>/dev/null | sort -u | tr '\n' ' ') || jobs=
    if [[ -n ${jobs// /} ]]; then
      say "cancelling jobs still queued or running: $jobs"
      # shellcheck disable=SC2086
      scancel $jobs 2>/dev/null || true
      wait_for 30 bash -c '[[ -z $(squeue -h 2>/dev/null) ]]' ||
        echo "cluster.sh: warning: jobs still listed 30 s after scancel: $(squeue -h | tr '\n' ';')" >&2
    fi
  fi
  # Order matters: slurmd hangs on a dead munge socket, so munged goes last.
  stop_daemon "$s" slurmd
  stop_daemon "$s" slurmctld
  stop_daemon "$s" munged
}

stop() {
  local s
  if ! s=$(state_dir); then
    say "not running (no state in $ENV_FILE)"
    rm -f "$ENV_FILE"
    return 0
  fi
  ((EUID == 0)) || die "stop needs root (the daemons run as root and munge)"
  mkdir -p "$HOME_DIR"
  exec 9>"$HOME_DIR/lock"
  flock -w 300 9 || die "another cluster.sh holds $HOME_DIR/lock"
  stop_cluster "$s"
  rm -f "$ENV_FILE"
  if [[ ${TRUTHSIM_SLURM_KEEP:-0} == 1 ]]; then
    say "kept $s"
  else
    rm -rf "$s"
  fi
}

status() {
  local s d rc=0
  if ! s=$(state_dir); then
    say "not running"
    return 3
  fi
  for d in "${DAEMONS[@]}"; do
    if alive "$s" "$d"; then say "$d running (PID $(cat "$s/run/$d.pid"))"; else say "$d NOT running"; rc=3; fi
  done
  say "state: $s"
  say "env: $ENV_FILE"
  if ((rc == 0)); then
    SLURM_CONF=$s/slurm.conf sinfo
    SLURM_CONF=$s/slurm.conf squeue
  fi
  return "$rc"
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *)
    echo "usage: $0 start|stop|status" >&2
    exit 2
    ;;
esac
