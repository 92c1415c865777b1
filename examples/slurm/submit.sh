#!/usr/bin/env bash
# Submits a sharded truthsim ensemble to Slurm: a K-task array (one shard per task) and a merge
# job that runs once every task succeeded (docs/distributed.md).
#
#   examples/slurm/submit.sh SCENARIO --tasks K [--outdir D] [--cpus-per-task C]
#                            [--runs N] [--seed S] [--run-arg ARG]… [--merge-arg ARG]…
#                            [-- extra sbatch args…]
#
#   SCENARIO          a built-in scenario name or a scenario file (made absolute)
#   --tasks K         number of shards = array tasks (at most the ensemble's reduction blocks)
#   --outdir D        where shard-I.mcap, merged.mcap, merge.rc and logs/ go
#                     (default ./truthsim-<scenario>-<date>); must be new or empty, and visible
#                     from every node
#   --cpus-per-task C threads per shard (default 1)
#   --runs N, --seed S   passed to every `truthsim run`
#   --run-arg ARG     any other `truthsim run` flag, one word per --run-arg (repeatable)
#   --merge-arg ARG   a `truthsim merge` flag, e.g. --merge-arg --allow-partial (repeatable)
#   -- …              given to both sbatch calls (partition, account, time limit, …)
#
# Prints `array_job=ID` and `merge_job=ID` on stdout (and a summary on stderr), and records the
# submission in D/submit.env so that examples/slurm/resume.sh D can rerun what is missing.
#
# Environment: TRUTHSIM (default `truthsim` on PATH; resolved to an absolute path, which the
# nodes must see), SBATCH (default `sbatch`).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
usage() {
  sed -n '5,8p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//' >&2
  echo "(see the header of $0 for the options)" >&2
  exit 2
}
die() {
  echo "submit.sh: error: $*" >&2
  exit 2
}
is_pos() { [[ $1 =~ ^[1-9][0-9]*$ ]]; }

scenario=
tasks=
outdir=
cpus=1
runs=
run_args=()
merge_args=()
sbatch_args=()
while (($# > 0)); do
  case $1 in
    --tasks | --outdir | --cpus-per-task | --runs | --seed | --run-arg | --merge-arg)
      (($# >= 2)) || die "$1 needs a value"
      ;;&
    --tasks) tasks=$2; shift 2 ;;
    --outdir) outdir=$2; shift 2 ;;
    --cpus-per-task) cpus=$2; shift 2 ;;
    --runs)
      [[ $2 =~ ^[0-9]+$ ]] && (($2 >= 2)) || die "--runs must be an integer of at least 2, not '$2'"
      runs=$2
      run_args+=(--runs "$2")
      shift 2
      ;;
    --seed) [[ $2 =~ ^[0-9]+$ ]] || die "--seed must be a non-negative integer, not '$2'"; run_args+=(--seed "$2"); shift 2 ;;
    --run-arg) run_args+=("$2"); shift 2 ;;
    --merge-arg) merge_args+=("$2"); shift 2 ;;
    --) shift; sbatch_args=("$@"); break ;;
    -h | --help) usage ;;
    -*) die "unknown option '$1' (sbatch options go after --)" ;;
    *)
      [[ -z $scenario ]] || die "one SCENARIO only (got '$scenario' and '$1')"
      scenario=$1
      shift
      ;;
  esac
done
[[ -n $scenario ]] || usage
[[ -n $tasks ]] || die "--tasks K is required"
is_pos "$tasks" || die "--tasks must be a positive integer, not '$tasks'"
is_pos "$cpus" || die "--cpus-per-task must be a positive integer, not '$cpus'"
# K above the number of reduction blocks is bad input (docs/distributed.md, "How sharding
# works"): say so now rather than in K failed tasks. 256 runs per block is a constant of the
# statistics contract (docs/reproducibility.md, REDUCTION_BLOCK_RUNS). Without --runs, truthsim
# checks it itself.
if [[ -n $runs ]] && ((tasks > (runs + 255) / 256)); then
  die "--tasks $tasks is more than the $(((runs + 255) / 256)) reduction blocks of 256 runs in --runs $runs"
fi

SBATCH=${SBATCH:-sbatch}
command -v "$SBATCH" >/dev/null 2>&1 || die "sbatch not found: is this a Slurm submit host? (set SBATCH to override)"
TRUTHSIM=${TRUTHSIM:-truthsim}
resolved=$(command -v "$TRUTHSIM" 2>/dev/null) || die "the truthsim binary '$TRUTHSIM' was not found (set TRUTHSIM=/path/to/truthsim)"
[[ $resolved == /* ]] || resolved=$(cd "$(dirname "$resolved")" && pwd)/$(basename "$resolved")
export TRUTHSIM=$resolved

if [[ -f $scenario ]]; then
  scenario=$(cd "$(dirname "$scenario")" && pwd)/$(basename "$scenario")
elif [[ $scenario == */* || $scenario == *.toml ]]; then
  die "scenario file '$scenario' not found"
elif names=$("$TRUTHSIM" scenarios 2>/dev/null | awk '{print $1}'); then
  grep -qxF -- "$scenario" <<<"$names" ||
    die "'$scenario' is neither a file nor a built-in scenario (truthsim scenarios lists: $(tr '\n' ' ' <<<"$names"))"
fi

if [[ -z $outdir ]]; then
  name=$(basename "$scenario" .toml)
  outdir=truthsim-$name-$(date +%Y%m%d-%H%M%S)
fi
mkdir -p "$outdir" || die "cannot create --outdir $outdir"
outdir=$(cd "$outdir" && pwd)
if [[ -e $outdir/submit.env ]] || compgen -G "$outdir/shard-*.mcap" >/dev/null; then
  die "$outdir already holds a submission (submit.env or shard logs): resume it with \
$here/resume.sh $outdir, or choose another --outdir"
fi
mkdir -p "$outdir/logs"

{
  echo "# truthsim Slurm submission, written by examples/slurm/submit.sh on $(date -Is); read by resume.sh"
  printf 'TRUTHSIM=%q\n' "$TRUTHSIM"
  printf 'SCENARIO=%q\n' "$scenario"
  printf 'TASKS=%q\n' "$tasks"
  printf 'CPUS_PER_TASK=%q\n' "$cpus"
  printf 'RUN_ARGS=(%s)\n' "$( ((${#run_args[@]})) && printf '%q ' "${run_args[@]}")"
  printf 'MERGE_ARGS=(%s)\n' "$( ((${#merge_args[@]})) && printf '%q ' "${merge_args[@]}")"
  printf 'SBATCH_ARGS=(%s)\n' "$( ((${#sbatch_args[@]})) && printf '%q ' "${sbatch_args[@]}")"
  echo 'ARRAY_JOBS=()'
  echo 'MERGE_JOBS=()'
} >"$outdir/submit.env"

# TRUTHSIM_SHARDS reaches the jobs through the submitting environment and --export=ALL, not
# as --export=ALL,VAR=…: with a variable list, each task's launch took up to ~1 s longer on the
# test cluster (measured: tasks 4.1–5.4 s against 3.8–3.9 s, docs/distributed.md §8).
# The array, then the merge on afterok: the merge starts only if every task exits 0, and
# --kill-on-invalid-dep cancels it as soon as one task fails or is cancelled (instead of leaving
# it pending forever with DependencyNeverSatisfied); resume.sh then reruns what is missing.
array_job=$(TRUTHSIM_SHARDS=$tasks "$SBATCH" --parsable --array="0-$((tasks - 1))" --cpus-per-task="$cpus" \
  --job-name=truthsim-shard --output="$outdir/logs/shard-%a.%A.out" \
  --export=ALL "${sbatch_args[@]}" \
  "$here/truthsim-array.sbatch" "$scenario" "$outdir" "${run_args[@]}") ||
  {
    rm -f "$outdir/submit.env" # nothing was submitted: the directory may be used again
    echo "submit.sh: error: sbatch refused the array job (its message is above)" >&2
    exit 1
  }
array_job=${array_job%%;*}
echo "ARRAY_JOBS+=($array_job)" >>"$outdir/submit.env"

merge_job=$(TRUTHSIM_SHARDS=$tasks "$SBATCH" --parsable --dependency="afterok:$array_job" --kill-on-invalid-dep=yes \
  --cpus-per-task=1 --job-name=truthsim-merge --output="$outdir/logs/merge.%j.out" \
  --export=ALL "${sbatch_args[@]}" \
  "$here/truthsim-merge.sbatch" "$outdir" "${merge_args[@]}") || {
  echo "submit.sh: error: sbatch refused the merge job (its message is above); cancelling the array $array_job" >&2
  scancel "$array_job" || true
  exit 1
}
merge_job=${merge_job%%;*}
echo "MERGE_JOBS+=($merge_job)" >>"$outdir/submit.env"

echo "submit.sh: $scenario in $tasks shards: array job $array_job, merge job $merge_job (after ok)" >&2
echo "submit.sh: results in $outdir (merged.mcap, merge.rc; Slurm output in logs/)" >&2
echo "array_job=$array_job"
echo "merge_job=$merge_job"
