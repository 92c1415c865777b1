#!/usr/bin/env bash
# Self-test of the local Slurm cluster, without truthsim: what e2e.sh relies on, job by job.
#
#   .ci/slurm/smoke.sh        exit 0 ok, 77 skipped (not root), 1 failed
#
# 1. a 4-task array of `true` plus an afterok job: the scheduling overhead alone;
# 2. a 4-task array of `sleep S` (two at a time on two cores) plus an afterok job that
#    concatenates the tasks' files: ideally 2·S;
# 3. the same, with task 2 cancelled (scancel) while it runs: it must leave no file, the afterok
#    job must be cancelled (--kill-on-invalid-dep), and `sbatch --array=2` plus a new afterok job
#    must give the same concatenation as 2.
# Starts the cluster (and stops it at the end) unless one is already running.
# Environment: SMOKE_SLEEP (S, default 2), SMOKE_TIMEOUT (per wait, default 120 s).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=lib.sh
. "$here/lib.sh"

S=${SMOKE_SLEEP:-2}
TMO=${SMOKE_TIMEOUT:-120}
work=$(mktemp -d "${TMPDIR:-/tmp}/truthsim-slurm-smoke.XXXXXX")
on_exit() {
  local rc=$?
  trap - EXIT
  ((rc == 0 || rc == 77)) || dump_diagnostics "$work"
  cluster_down
  rm -rf "$work"
  exit "$rc"
}
trap on_exit EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

cluster_up

cat >"$work/task.sh" <<'EOF'
#!/usr/bin/env bash
# smoke task: sleep, then leave out/task-ID (through a temporary name: a cancelled task leaves none)
set -euo pipefail
sleep "$2"
tmp=$1/.task-$SLURM_ARRAY_TASK_ID.$SLURM_JOB_ID
echo "task $SLURM_ARRAY_TASK_ID" >"$tmp"
mv "$tmp" "$1/task-$SLURM_ARRAY_TASK_ID"
EOF
chmod +x "$work/task.sh"

# array_and_merge DIR SLEEP [ARRAY_SPEC]: submit; sets A (array id) and M (merge id).
array_and_merge() {
  local d=$1 s=$2 spec=${3:-0-3}
  mkdir -p "$d"
  A=$(sbatch --parsable --array="$spec" --cpus-per-task=1 -o "$d/%A_%a.out" "$work/task.sh" "$d" "$s")
  M=$(sbatch --parsable --dependency=afterok:"$A" --kill-on-invalid-dep=yes -o "$d/merge.out" \
    --wrap "cat $d/task-0 $d/task-1 $d/task-2 $d/task-3 > $d/all")
}
# timed DIR SLEEP: submit, wait; sets T_ARRAY and T_TOTAL (seconds from submission).
timed() {
  local t0
  t0=$(now)
  array_and_merge "$1" "$2"
  wait_gone "$TMO" "$A" || fail "array $A did not finish"
  T_ARRAY=$(secs "$t0" "$(now)")
  wait_gone "$TMO" "$M" || fail "afterok job $M did not finish"
  T_TOTAL=$(secs "$t0" "$(now)")
  [[ $(job_state "$M") == COMPLETED ]] || fail "afterok job $M: $(job_state "$M")"
}
expected=$(printf 'task %s\n' 0 1 2 3)

timed "$work/trivial" 0
log "4 × true (2 at a time) + afterok: array ${T_ARRAY} s, with afterok ${T_TOTAL} s"
trivial_total=$T_TOTAL

timed "$work/sleep" "$S"
[[ $(cat "$work/sleep/all") == "$expected" ]] || fail "afterok job's output: $(cat "$work/sleep/all")"
log "4 × sleep $S (2 at a time; ideal $((2 * S)) s) + afterok: array ${T_ARRAY} s, with afterok ${T_TOTAL} s"
sleep_array=$T_ARRAY
sleep_total=$T_TOTAL

# 3. Cancel task 2 while it runs, then resubmit only index 2.
d=$work/cancel
t0=$(now)
array_and_merge "$d" "$S"
wait_running "$TMO" "${A}_2" || fail "task ${A}_2 never ran"
sleep 0.5
[[ $(queued "${A}_2" | awk '{print $2}') == RUNNING ]] || fail "task ${A}_2 ended before it could be cancelled (raise SMOKE_SLEEP)"
scancel "${A}_2"
log "cancelled task ${A}_2 while running"
wait_gone "$TMO" "$A" || fail "array $A did not finish after the cancel"
states=$(task_states "$A")
log "array $A after the cancel: $(tr '\n' ';' <<<"$states")"
[[ $(awk '$1 == 2 {print $2}' <<<"$states") == CANCELLED ]] || fail "task 2 is not CANCELLED"
for i in 0 1 3; do
  [[ $(awk -v i="$i" '$1 == i {print $2}' <<<"$states") == COMPLETED ]] || fail "task $i is not COMPLETED"
done
[[ ! -e $d/task-2 ]] || fail "the cancelled task left its file"
wait_gone 30 "$M" || fail "the afterok job $M was not cancelled by --kill-on-invalid-dep"
[[ $(job_state "$M") == CANCELLED ]] || fail "afterok job $M: $(job_state "$M"), expected CANCELLED"
A0=$A
array_and_merge "$d" "$S" 2
wait_gone "$TMO" "$A,$M" || fail "resubmitted task $A or its afterok job $M did not finish"
[[ $(task_states "$A") == "2 COMPLETED 0:0" ]] || fail "resubmitted array $A: $(task_states "$A")"
[[ $(job_state "$M") == COMPLETED ]] || fail "afterok job $M: $(job_state "$M")"
[[ $(cat "$d/all") == "$(cat "$work/sleep/all")" ]] || fail "after the resubmission: $(cat "$d/all")"
log "resubmitted index 2 as $A (array $A0's task 2 was cancelled); afterok output identical; $(secs "$t0" "$(now)") s in all"

echo "SMOKE OK: trivial array+afterok ${trivial_total} s; sleep-$S array ${sleep_array} s (ideal $((2 * S))), +afterok ${sleep_total} s"
