#!/usr/bin/env bash
# Finishes a sharded truthsim ensemble that submit.sh started: resubmits only the array indices
# whose shard log is missing (a failed, cancelled or timed-out task leaves none), then a new merge
# on afterok (docs/distributed.md). A shard is deterministic, so the rerun gives the same bits and
# the merged log is the one an uninterrupted array would have produced.
#
#   examples/slurm/resume.sh OUTDIR [--dry-run] [-- extra sbatch args…]
#
# OUTDIR is submit.sh's --outdir; the scenario, flags and sbatch arguments recorded in
# OUTDIR/submit.env are reused (extra sbatch args are appended). It refuses while a task of an
# earlier array of OUTDIR is still queued or running (wait for it, or scancel it), and cancels an
# earlier merge job of OUTDIR that is still queued when shards are missing (it could never run).
# Prints `array_job=ID` (when shards were missing) and `merge_job=ID` on stdout.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
die() {
  echo "resume.sh: error: $*" >&2
  exit 2
}

outdir=
dry=0
extra=()
while (($# > 0)); do
  case $1 in
    --dry-run) dry=1; shift ;;
    --) shift; extra=("$@"); break ;;
    -h | --help) sed -n '7p' "${BASH_SOURCE[0]}" | sed 's/^# //' >&2; exit 2 ;;
    -*) die "unknown option '$1' (sbatch options go after --)" ;;
    *) [[ -z $outdir ]] || die "one OUTDIR only"; outdir=$1; shift ;;
  esac
done
[[ -n $outdir ]] || die "usage: resume.sh OUTDIR [--dry-run] [-- extra sbatch args…]"
[[ -d $outdir ]] || die "$outdir is not a directory"
outdir=$(cd "$outdir" && pwd)
[[ -f $outdir/submit.env ]] || die "$outdir/submit.env not found: $outdir was not made by submit.sh"
# shellcheck source=/dev/null
. "$outdir/submit.env"
[[ ${TASKS:-} =~ ^[1-9][0-9]*$ ]] || die "$outdir/submit.env has no valid TASKS"
SBATCH=${SBATCH:-sbatch}
command -v "$SBATCH" >/dev/null 2>&1 || die "sbatch not found: is this a Slurm submit host?"
export TRUTHSIM
[[ -x $TRUTHSIM ]] || die "the truthsim binary recorded in submit.env, $TRUTHSIM, is not there any more"

# Earlier jobs of this directory that Slurm still lists as queued or running.
queued() { (($# == 0)) || squeue -h -r -j "$(IFS=,; echo "$*")" -o '%i %T' 2>/dev/null || true; }
active=$(queued "${ARRAY_JOBS[@]}")
if [[ -n $active ]]; then
  echo "resume.sh: tasks of earlier arrays of $outdir are still queued or running:" >&2
  sed 's/^/  /' <<<"$active" >&2
  die "wait for them to end (or scancel them), then run resume.sh again"
fi

missing=()
for ((i = 0; i < TASKS; i++)); do
  [[ -e $outdir/shard-$i.mcap ]] || missing+=("$i")
done
pending_merge=$(queued "${MERGE_JOBS[@]}")

if ((${#missing[@]} == 0)); then
  if [[ -n $pending_merge ]]; then
    echo "resume.sh: all $TASKS shard logs are there and merge job(s) are still queued: ${pending_merge//$'\n'/; }" >&2
    exit 0
  fi
  if [[ -f $outdir/merged.mcap && -f $outdir/merge.rc ]]; then
    echo "resume.sh: nothing to do: $outdir/merged.mcap is there (merge exit $(cat "$outdir/merge.rc"))" >&2
    exit 0
  fi
  echo "resume.sh: all $TASKS shard logs are there, no merged log: submitting the merge" >&2
else
  echo "resume.sh: missing shard logs for index(es) ${missing[*]} of $TASKS" >&2
fi
((dry)) && { echo "resume.sh: --dry-run: nothing submitted" >&2; exit 0; }

sbatch_all=("${SBATCH_ARGS[@]}" "${extra[@]}")
if [[ -n $pending_merge ]]; then
  # A shard is missing and no task is left to make it: the old merge can never start.
  ids=$(awk '{print $1}' <<<"$pending_merge" | tr '\n' ' ')
  echo "resume.sh: cancelling the earlier merge job(s) $ids(superseded)" >&2
  # shellcheck disable=SC2086
  scancel $ids || true
fi
# Leftovers of cancelled tasks (no task of this directory is running, checked above).
rm -f "$outdir"/.shard-*.partial.mcap "$outdir"/.merged.*.partial.mcap

dependency=()
if ((${#missing[@]} > 0)); then
  list=$(IFS=,; echo "${missing[*]}")
  array_job=$(TRUTHSIM_SHARDS=$TASKS "$SBATCH" --parsable --array="$list" --cpus-per-task="$CPUS_PER_TASK" \
    --job-name=truthsim-shard --output="$outdir/logs/shard-%a.%A.out" \
    --export=ALL "${sbatch_all[@]}" \
    "$here/truthsim-array.sbatch" "$SCENARIO" "$outdir" "${RUN_ARGS[@]}") ||
    { echo "resume.sh: error: sbatch refused the array job (its message is above)" >&2; exit 1; }
  array_job=${array_job%%;*}
  echo "ARRAY_JOBS+=($array_job)" >>"$outdir/submit.env"
  dependency=(--dependency="afterok:$array_job" --kill-on-invalid-dep=yes)
  echo "array_job=$array_job"
fi
merge_job=$(TRUTHSIM_SHARDS=$TASKS "$SBATCH" --parsable "${dependency[@]}" --cpus-per-task=1 \
  --job-name=truthsim-merge --output="$outdir/logs/merge.%j.out" \
  --export=ALL "${sbatch_all[@]}" \
  "$here/truthsim-merge.sbatch" "$outdir" "${MERGE_ARGS[@]}") || {
  echo "resume.sh: error: sbatch refused the merge job (its message is above)" >&2
  [[ -z ${array_job:-} ]] || { echo "resume.sh: cancelling the array $array_job" >&2; scancel "$array_job" || true; }
  exit 1
}
merge_job=${merge_job%%;*}
echo "MERGE_JOBS+=($merge_job)" >>"$outdir/submit.env"
echo "resume.sh: ${array_job:+array job $array_job (index(es) ${missing[*]}), }merge job $merge_job" >&2
echo "merge_job=$merge_job"
