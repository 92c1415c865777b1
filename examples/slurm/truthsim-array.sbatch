#!/usr/bin/env bash
#SBATCH --job-name=truthsim-shard
#SBATCH --cpus-per-task=1
#SBATCH --output=truthsim-shard-%A_%a.out
#
# One shard of a truthsim ensemble per Slurm array task (docs/distributed.md):
#
#   sbatch --array=0-$((K - 1)) truthsim-array.sbatch SCENARIO OUTDIR [truthsim run flags…]
#
# Task I runs `truthsim run SCENARIO --shard auto` (I and K from the array: SLURM_ARRAY_TASK_ID and
# the array's bounds) on SLURM_CPUS_PER_TASK threads and leaves OUTDIR/shard-I.mcap — only when the
# shard finished: truthsim writes to a hidden partial file that is renamed on success, so a
# cancelled, failed or interrupted task leaves no shard-I.mcap (an interrupted truthsim finalizes
# its log marked `interrupted`; that log is discarded here). A task whose shard-I.mcap already
# exists does nothing: resubmitting a whole array only computes what is missing.
#
# Every task of one ensemble must get the same SCENARIO and run flags (--runs, --seed, …): a shard
# is deterministic, so rerunning a task gives the same shard bit for bit.
#
# Environment:
#   TRUTHSIM         the truthsim binary (default: `truthsim` on PATH); must exist on the node
#   TRUTHSIM_SHARDS  K, the number of shards. Needed when the array is not exactly 0…K-1, e.g. a
#                    resubmission of some indices (`sbatch --array=2 …`: Slurm then reports the
#                    bounds 2…2, from which `--shard auto` would infer K = 1); the task then runs
#                    `--shard I/K`. submit.sh and resume.sh always set it.
set -euo pipefail

die() {
  echo "truthsim-array: error: $2" >&2
  exit "$1"
}
is_uint() { [[ $1 =~ ^[0-9]+$ ]]; }

TRUTHSIM=${TRUTHSIM:-truthsim}
(($# >= 2)) || die 2 "usage: sbatch --array=0-\$((K-1)) truthsim-array.sbatch SCENARIO OUTDIR [truthsim run flags…]"
scenario=$1
outdir=$2
shift 2

[[ -n ${SLURM_ARRAY_TASK_ID:-} ]] ||
  die 2 "SLURM_ARRAY_TASK_ID is not set: submit this script as an array, sbatch --array=0-\$((K-1)) …"
command -v "$TRUTHSIM" >/dev/null 2>&1 ||
  die 2 "the truthsim binary '$TRUTHSIM' is not on this node (set TRUTHSIM to its path on a shared filesystem)"
mkdir -p "$outdir" || die 3 "cannot create the output directory $outdir"
[[ -w $outdir ]] || die 3 "the output directory $outdir is not writable"

task=$SLURM_ARRAY_TASK_ID
tmin=${SLURM_ARRAY_TASK_MIN:-}
tmax=${SLURM_ARRAY_TASK_MAX:-}
tcount=${SLURM_ARRAY_TASK_COUNT:-}
tstep=${SLURM_ARRAY_TASK_STEP:-1}
# The array is exactly 0…K-1 when it starts at 0, has step 1 and no gaps (count = max + 1).
whole_array() {
  [[ $tmin == 0 && $tstep == 1 ]] && is_uint "$tmax" && [[ -z $tcount || $tcount == $((tmax + 1)) ]]
}

if [[ -n ${TRUTHSIM_SHARDS:-} ]]; then
  is_uint "$TRUTHSIM_SHARDS" && ((TRUTHSIM_SHARDS >= 1)) ||
    die 2 "TRUTHSIM_SHARDS must be a positive integer, not '$TRUTHSIM_SHARDS'"
  ((task < TRUTHSIM_SHARDS)) ||
    die 2 "array task $task is not a shard of $TRUTHSIM_SHARDS (indices are 0…$((TRUTHSIM_SHARDS - 1)))"
  if whole_array && ((tmax + 1 == TRUTHSIM_SHARDS)); then
    shard=(--shard auto)
  else
    shard=(--shard "$task/$TRUTHSIM_SHARDS")
  fi
  shards=$TRUTHSIM_SHARDS
else
  whole_array || die 2 "this array (tasks $tmin…$tmax, step $tstep, ${tcount:-?} tasks) is not 0…K-1, so \
the shard count cannot be taken from it: set TRUTHSIM_SHARDS=K (TRUTHSIM_SHARDS=K sbatch --export=ALL …), \
as resume.sh does"
  shard=(--shard auto)
  shards=$((tmax + 1))
fi

final=$outdir/shard-$task.mcap
if [[ -e $final ]]; then
  echo "truthsim-array: $final exists (shard $task/$shards already done): nothing to do"
  exit 0
fi
# Hidden (not matched by shard-*.mcap) and unique per Slurm job, so two copies of one index
# never write the same file.
part=$outdir/.shard-$task.${SLURM_JOB_ID:-$$}.partial.mcap
trap 'rm -f "$part"' EXIT
# scancel sends SIGTERM to the whole job: truthsim stops, then this shell exits through the EXIT
# trap above (without a TERM trap bash would die without running it).
trap 'exit 143' TERM
trap 'exit 130' INT

threads=${SLURM_CPUS_PER_TASK:-1}
echo "truthsim-array: shard $task/$shards of $scenario on $threads thread(s), job ${SLURM_JOB_ID:-?} on $(hostname -s)"
rc=0
"$TRUTHSIM" run "$scenario" "${shard[@]}" --threads "$threads" --out "$part" "$@" || rc=$?
case $rc in
  0 | 1)
    # 0/1: the run completed and its log is complete (1 = this shard's own tests rejected; the
    # verdict that counts is the merge's). Anything else (2 bad input, 3 runtime failure,
    # 130 interrupted) leaves no shard log.
    [[ -s $part ]] || die 3 "truthsim exited $rc but wrote no log at $part"
    mv -f "$part" "$final"
    echo "truthsim-array: wrote $final (truthsim exit $rc)"
    ;;
  2) die 2 "truthsim exited 2 (bad input, its message is above): no shard log for task $task; fix the scenario or flags (a rerun fails the same way)" ;;
  130 | 143) die "$rc" "truthsim was interrupted (exit $rc): no shard log for task $task; rerun this index (the shard is deterministic)" ;;
  *) die "$rc" "truthsim exited $rc: no shard log for task $task; rerun this index (the shard is deterministic)" ;;
esac
