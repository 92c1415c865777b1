# shellcheck shell=bash
# Helpers for .ci/slurm/smoke.sh and .ci/slurm/e2e.sh (sourced, not run).
#
# cluster_up starts the local cluster (or uses one that is already running) and sources its env;
# cluster_down stops it again only if cluster_up started it. Both scripts call cluster_down from
# their EXIT trap, so the daemons are stopped on every path out.

CI_SLURM_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CLUSTER=$CI_SLURM_DIR/cluster.sh
CLUSTER_ENV=${TRUTHSIM_SLURM_HOME:-${TMPDIR:-/tmp}/truthsim-slurm}/env
STARTED_CLUSTER=0
POLL=0.2 # seconds between squeue polls (also the resolution of the measured wall times)

log() { printf '[%s] %s\n' "$(date +%T)" "$*"; }
fail() {
  printf '[%s] FAIL: %s\n' "$(date +%T)" "$*" >&2
  exit 1
}
now() { printf '%s' "$EPOCHREALTIME"; }
secs() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", b - a }'; }
ratio() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", a / b }'; }

cluster_up() {
  if "$CLUSTER" status >/dev/null 2>&1; then
    log "using the local Slurm cluster that is already running (it will be left running)"
  else
    local rc=0 t0
    t0=$(now)
    "$CLUSTER" start || rc=$?
    if ((rc == 77)); then
      echo "SKIP: the Slurm tests need root to install and run slurmd and munged"
      exit 77
    fi
    ((rc == 0)) || fail "could not start the local Slurm cluster (cluster.sh start exited $rc)"
    STARTED_CLUSTER=1
    log "cluster up in $(secs "$t0" "$(now)") s (install included when it was needed)"
  fi
  # shellcheck source=/dev/null
  . "$CLUSTER_ENV"
}

cluster_down() {
  ((STARTED_CLUSTER)) || return 0
  STARTED_CLUSTER=0
  "$CLUSTER" stop || echo "WARNING: cluster.sh stop failed" >&2
}

# What is useful after a failure: the queue, the jobs' Slurm output and the daemons' logs.
dump_diagnostics() {
  local work=$1 f
  {
    echo "---- squeue"
    squeue 2>&1 || true
    for f in $(find "$work" -name '*.out' 2>/dev/null | sort); do
      echo "---- $f (last 20 lines)"
      tail -n 20 "$f"
    done
    for f in "${TRUTHSIM_SLURM_STATE:-/nonexistent}"/log/slurm*.log; do
      [[ -f $f ]] || continue
      echo "---- $f (last 20 lines)"
      tail -n 20 "$f"
    done
  } >&2
}

# queued JOBSPEC: "id state" of every task of JOBSPEC (comma-separated ids, or ID_TASK) that is
# still pending, running or completing; nothing once they are all done (or unknown to Slurm).
queued() { squeue -h -r -j "$1" -t PD,R,CG,CF,S -o '%i %T' 2>/dev/null || true; }

# wait_gone TIMEOUT JOBSPEC: poll until nothing of JOBSPEC is queued.
wait_gone() {
  local limit=$1 spec=$2 t0
  t0=$(now)
  while [[ -n $(queued "$spec") ]]; do
    if awk -v a="$t0" -v b="$(now)" -v l="$limit" 'BEGIN { exit !(b - a > l) }'; then
      echo "still queued after ${limit}s:" >&2
      queued "$spec" >&2
      return 1
    fi
    sleep "$POLL"
  done
}

# wait_running TIMEOUT JOB_TASK: poll until the task is RUNNING; fails if it ends first.
wait_running() {
  local limit=$1 spec=$2 t0 st
  t0=$(now)
  while :; do
    st=$(queued "$spec" | awk '{print $2}')
    [[ $st == RUNNING ]] && return 0
    [[ -z $st ]] && { echo "$spec ended before it was seen running" >&2; return 1; }
    if awk -v a="$t0" -v b="$(now)" -v l="$limit" 'BEGIN { exit !(b - a > l) }'; then
      echo "$spec not running after ${limit}s (state $st)" >&2
      return 1
    fi
    sleep "$POLL"
  done
}

# task_states JOB: "task state exit" per array task of JOB, from slurmctld's memory (MinJobAge).
task_states() {
  scontrol -o show job "$1" 2>/dev/null |
    sed -nE 's/.*ArrayTaskId=([^ ]+).*JobState=([^ ]+).*ExitCode=([^ ]+).*/\1 \2 \3/p' | sort -n
}
# job_state JOB and job_exit JOB: a single job's JobState and ExitCode (N:signal).
job_state() { scontrol -o show job "$1" 2>/dev/null | sed -nE 's/.*JobState=([^ ]+).*/\1/p' | head -n 1; }
job_exit() { scontrol -o show job "$1" 2>/dev/null | sed -nE 's/.* ExitCode=([^ ]+).*/\1/p' | head -n 1; }
