#!/usr/bin/env bash
# End to end on a real (local, one-node) Slurm cluster: truthsim's shards and merge (docs/distributed.md,
# docs/distributed.md) through examples/slurm/, against a single-machine run.
#
#   .ci/slurm/e2e.sh TRUTHSIM [LOG_MESSAGES]
#
#   TRUTHSIM      the truthsim binary under test (built by the caller: this script builds nothing)
#   LOG_MESSAGES  examples/log_messages.rs built (default: TRUTHSIM's directory/examples/log_messages,
#                 i.e. target/release/examples/log_messages next to target/release/truthsim)
#
# 1. starts the cluster (.ci/slurm/cluster.sh; exit 77 = skipped when not root), or uses one that
#    is already running;
# 2. runs the scenario on this machine alone (all cores) for the reference log and exit code;
# 3. submits a 4-task array (one CPU per task: two at a time on two cores) and its afterok merge
#    with examples/slurm/submit.sh, waits (squeue), and requires every data record of the merged
#    log (log_messages, sorted) and the exit code to equal the reference — the run_config apart
#    from its "merged_from" list, which must be there;
# 4. again, cancelling task 2 while it runs (scancel): it must leave no shard log and the merge
#    must be cancelled; examples/slurm/resume.sh resubmits index 2 and a merge, whose log and exit
#    code must equal the reference too;
# 5. prints the wall times (single machine, array, array + merge) and stops the cluster (trap, on
#    every path out) if it started it.
#
# Exit: 0 passed, 1 failed (with the jobs' output and the daemons' logs), 2 usage, 77 skipped.
# Environment (defaults): E2E_SCENARIO (ex4_18_ins_1d), E2E_RUNS (100000), E2E_TASKS (4),
#   E2E_SEED (the scenario's), E2E_TIMEOUT (900 s per wait), E2E_CANCEL_AFTER (1 s of running
#   before the cancel), E2E_MAX_RATIO (unset: the array/single wall-time ratio is reported, and
#   only a warning above 1.5; set, e.g. 1.5, to fail above it), E2E_KEEP=1 (keep the work dir).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/../.." && pwd)
# shellcheck source=lib.sh
. "$here/lib.sh"

usage() {
  sed -n '5,9p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2
  exit 2
}
(($# >= 1 && $# <= 2)) || usage
abspath() { [[ $1 == /* ]] && printf '%s\n' "$1" || printf '%s/%s\n' "$(cd "$(dirname "$1")" && pwd)" "$(basename "$1")"; }
[[ -x $1 && -f $1 ]] || { echo "e2e.sh: $1 is not an executable file (build truthsim first)" >&2; exit 2; }
TRUTHSIM=$(abspath "$1")
LOG_MESSAGES=${2:-$(dirname "$TRUTHSIM")/examples/log_messages}
[[ -x $LOG_MESSAGES && -f $LOG_MESSAGES ]] || {
  echo "e2e.sh: $LOG_MESSAGES is not an executable file (cargo build --release --example log_messages)" >&2
  exit 2
}
LOG_MESSAGES=$(abspath "$LOG_MESSAGES")
export TRUTHSIM

SCENARIO=${E2E_SCENARIO:-ex4_18_ins_1d}
RUNS=${E2E_RUNS:-100000}
TASKS=${E2E_TASKS:-4}
SEED=${E2E_SEED:-}
TMO=${E2E_TIMEOUT:-900}
CANCEL_AFTER=${E2E_CANCEL_AFTER:-1}
((TASKS >= 3)) || { echo "e2e.sh: E2E_TASKS must be at least 3 (task 2 is cancelled)" >&2; exit 2; }

# Skipped, not failed, where Slurm cannot be installed and run (cluster.sh start would say 77 too).
if ((EUID != 0)) && ! "$CLUSTER" status >/dev/null 2>&1; then
  echo "SKIP: the Slurm tests need root to install and run slurmd and munged"
  exit 77
fi
# The contract under test must be there: fail loudly rather than test something else.
if ! "$TRUTHSIM" run --help 2>&1 | grep -q -- '--shard' || ! "$TRUTHSIM" merge --help >/dev/null 2>&1; then
  echo "e2e.sh: $TRUTHSIM has no \`run --shard\` or no \`merge\` (docs/distributed.md): nothing to test" >&2
  exit 1
fi

work=$(mktemp -d "${TMPDIR:-/tmp}/truthsim-slurm-e2e.XXXXXX")
# The work directory must be readable by the jobs (they run as the submitting user: fine here).
on_exit() {
  local rc=$?
  trap - EXIT
  ((rc == 0 || rc == 77)) || dump_diagnostics "$work"
  cluster_down
  if [[ ${E2E_KEEP:-0} == 1 ]] || ((rc != 0 && rc != 77)); then
    echo "e2e.sh: work directory kept: $work" >&2
  else
    rm -rf "$work"
  fi
  exit "$rc"
}
trap on_exit EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

cluster_up
log "truthsim: $TRUTHSIM; scenario $SCENARIO, $RUNS runs, $TASKS shards; work in $work"

run_args=(--runs "$RUNS" --quiet)
[[ -z $SEED ]] || run_args+=(--seed "$SEED")
submit_args=()
for a in "${run_args[@]}"; do submit_args+=(--run-arg "$a"); done

# digest LOG OUT: the log's records, the merge's own "merged_from" removed from the run_config
# (the one difference docs/distributed.md allows), sorted. Fails if a merged log lacks merged_from.
digest() {
  local log=$1 out=$2 raw=$2.raw
  "$LOG_MESSAGES" "$log" >"$raw" || fail "log_messages could not read $log"
  if [[ $3 == merged ]]; then
    grep -q '^metadata truthsim\.run_config .*"merged_from": ' "$raw" ||
      fail "$log: its truthsim.run_config has no merged_from list"
  fi
  sed -E '/^metadata truthsim\.run_config /{
      s/"merged_from": "(\\.|[^"\\])*"(, )?//
      s/, \}$/}/
    }' "$raw" | LC_ALL=C sort >"$out"
  rm -f "$raw"
}

# same_as_single NAME DIR: DIR/merged.mcap and DIR/merge.rc against the single-machine run.
same_as_single() {
  local name=$1 d=$2
  [[ -f $d/merge.rc ]] || fail "$name: the merge job left no merge.rc"
  local rc
  rc=$(cat "$d/merge.rc")
  [[ $rc == 0 || $rc == 1 ]] || fail "$name: truthsim merge exited $rc (see $d/logs)"
  [[ -f $d/merged.mcap ]] || fail "$name: no merged.mcap"
  [[ $rc == "$single_rc" ]] || fail "$name: merge exited $rc, the single-machine run $single_rc"
  digest "$d/merged.mcap" "$d/merged.records" merged
  if ! cmp -s "$work/single.records" "$d/merged.records"; then
    {
      echo "$name: the merged log differs from the single-machine log"
      echo "records only in the single-machine log (<) or only in the merged one (>), by topic:"
      diff "$work/single.records" "$d/merged.records" | grep '^[<>]' | awk '{print $1, $2, $3}' |
        sort | uniq -c | sort -rn | head -n 20
      echo "first differences (cut at 200 characters):"
      diff "$work/single.records" "$d/merged.records" | grep '^[<>]' | cut -c1-200 | head -n 10
    } >&2
    fail "$name: merged log not identical to the single-machine log"
  fi
  log "$name: merged log identical to the single-machine one ($(wc -l <"$d/merged.records") records), exit $rc"
}

# all_completed ARRAY N: every one of the N tasks COMPLETED with exit 0.
all_completed() {
  local states
  states=$(task_states "$1")
  [[ $(grep -c ' COMPLETED 0:0$' <<<"$states") == "$2" ]] ||
    fail "array $1: not all $2 tasks completed: $(tr '\n' ';' <<<"$states")"
}

# submit DIR: examples/slurm/submit.sh; sets A and M.
submit() {
  local out
  out=$("$repo/examples/slurm/submit.sh" "$SCENARIO" --tasks "$TASKS" --outdir "$1" \
    --cpus-per-task 1 "${submit_args[@]}") || fail "submit.sh failed"
  A=$(sed -n 's/^array_job=//p' <<<"$out")
  M=$(sed -n 's/^merge_job=//p' <<<"$out")
  [[ $A =~ ^[0-9]+$ && $M =~ ^[0-9]+$ ]] || fail "submit.sh printed no job ids: $out"
}

# 2. The reference: this machine alone, all cores.
threads=$(nproc)
t0=$(now)
single_rc=0
"$TRUTHSIM" run "$SCENARIO" "${run_args[@]}" --threads "$threads" --out "$work/single.mcap" \
  >"$work/single.out" 2>&1 || single_rc=$?
t_single=$(secs "$t0" "$(now)")
[[ $single_rc == 0 || $single_rc == 1 ]] || { cat "$work/single.out" >&2; fail "the single-machine run exited $single_rc"; }
digest "$work/single.mcap" "$work/single.records" single
log "single machine ($threads threads): ${t_single} s, exit $single_rc, $(wc -l <"$work/single.records") records"

# 3. The array and its merge.
d=$work/array
t0=$(now)
submit "$d"
log "array job $A ($TASKS tasks), merge job $M (afterok)"
wait_gone "$TMO" "$A" || fail "array $A did not finish within ${TMO}s"
t_array=$(secs "$t0" "$(now)")
wait_gone "$TMO" "$M" || fail "merge job $M did not finish within ${TMO}s"
t_total=$(secs "$t0" "$(now)")
all_completed "$A" "$TASKS"
log "array ${t_array} s, array + merge ${t_total} s (merge job $(job_state "$M"), exit $(job_exit "$M"))"
same_as_single "array + merge" "$d"

# 4. Cancel task 2 while it runs; resume.sh reruns index 2 and the merge.
d=$work/cancel
submit "$d"
log "array job $A, merge job $M: cancelling task ${A}_2 once it has run ${CANCEL_AFTER} s"
wait_running "$TMO" "${A}_2" || fail "task ${A}_2 never ran"
sleep "$CANCEL_AFTER"
[[ $(queued "${A}_2" | awk '{print $2}') == RUNNING ]] ||
  fail "task ${A}_2 ended within ${CANCEL_AFTER}s, before it could be cancelled (raise E2E_RUNS)"
scancel "${A}_2"
wait_gone "$TMO" "$A" || fail "array $A did not finish after the cancel"
states=$(task_states "$A")
[[ $(awk '$1 == 2 {print $2}' <<<"$states") == CANCELLED ]] || fail "task 2 of $A is not CANCELLED: $(tr '\n' ';' <<<"$states")"
[[ $(grep -c ' COMPLETED 0:0$' <<<"$states") == $((TASKS - 1)) ]] || fail "array $A: $(tr '\n' ';' <<<"$states")"
[[ ! -e $d/shard-2.mcap ]] || fail "the cancelled task 2 left a shard log"
wait_gone 60 "$M" || fail "merge job $M still queued 60 s after task 2 was cancelled (--kill-on-invalid-dep)"
[[ $(job_state "$M") == CANCELLED ]] || fail "merge job $M: $(job_state "$M"), expected CANCELLED"
[[ ! -e $d/merged.mcap ]] || fail "a merged log appeared although task 2 was cancelled"
log "task 2 cancelled, no shard-2.mcap, merge $M cancelled; resuming"
out=$("$repo/examples/slurm/resume.sh" "$d") || fail "resume.sh failed"
A2=$(sed -n 's/^array_job=//p' <<<"$out")
M2=$(sed -n 's/^merge_job=//p' <<<"$out")
[[ $A2 =~ ^[0-9]+$ && $M2 =~ ^[0-9]+$ ]] || fail "resume.sh printed no job ids: $out"
wait_gone "$TMO" "$A2,$M2" || fail "resubmitted jobs $A2, $M2 did not finish"
[[ $(task_states "$A2") == "2 COMPLETED 0:0" ]] || fail "resubmitted array $A2 is not index 2 alone, completed: $(task_states "$A2")"
same_as_single "cancel task 2 + resume" "$d"

# 5. Wall times.
r_array=$(ratio "$t_array" "$t_single")
r_total=$(ratio "$t_total" "$t_single")
echo "WALL single machine ${t_single} s; array ${t_array} s (×${r_array}); array + merge ${t_total} s (×${r_total}); target array ≤ 1.5 × single"
if awk -v r="$r_array" 'BEGIN { exit !(r > 1.5) }'; then
  echo "WARNING: the array took more than 1.5 × the single-machine run" >&2
fi
if [[ -n ${E2E_MAX_RATIO:-} ]] && awk -v r="$r_array" -v m="$E2E_MAX_RATIO" 'BEGIN { exit !(r > m) }'; then
  fail "array/single wall-time ratio ${r_array} above E2E_MAX_RATIO=${E2E_MAX_RATIO}"
fi
echo "E2E OK"
