#!/usr/bin/env bash
#SBATCH --job-name=truthsim-merge
#SBATCH --cpus-per-task=1
#SBATCH --output=truthsim-merge-%j.out
#
# Merges the shard logs of a truthsim array into OUTDIR/merged.mcap (docs/distributed.md):
#
#   sbatch --dependency=afterok:ARRAY_JOB_ID truthsim-merge.sbatch OUTDIR [truthsim merge flags…]
#
# runs `truthsim merge OUTDIR/shard-*.mcap --out OUTDIR/merged.mcap` (shards in index order) and
# exits like truthsim: 0 accepted, 1 rejected (Slurm then shows the job as FAILED: the ensemble was
# rejected, the merged log is complete), 2 bad input, 3 runtime failure. The exit code is also
# written to OUTDIR/merge.rc, since without an accounting database Slurm forgets finished jobs.
# `--allow-partial` merges the shards that are there into a log marked `partial`.
#
# Environment:
#   TRUTHSIM         the truthsim binary (default: `truthsim` on PATH)
#   TRUTHSIM_SHARDS  K: when set, exactly shard-0 … shard-(K-1) are merged and a missing one is an
#                    error that names it (unless --allow-partial); when unset, every shard-*.mcap.
set -euo pipefail

die() {
  echo "truthsim-merge: error: $2" >&2
  exit "$1"
}

TRUTHSIM=${TRUTHSIM:-truthsim}
(($# >= 1)) || die 2 "usage: sbatch --dependency=afterok:ARRAY_JOB_ID truthsim-merge.sbatch OUTDIR [truthsim merge flags…]"
outdir=$1
shift
[[ -d $outdir ]] || die 2 "$outdir is not a directory"
# The exit code, whatever the path out (a missing shard included), for whoever waits on this job.
part=
rm -f "$outdir/merge.rc"
trap 'rc=$?; [[ -z $part ]] || rm -f "$part"; echo "$rc" >"$outdir/merge.rc" 2>/dev/null || true' EXIT
command -v "$TRUTHSIM" >/dev/null 2>&1 ||
  die 2 "the truthsim binary '$TRUTHSIM' is not on this node (set TRUTHSIM to its path on a shared filesystem)"
partial=0
for a in "$@"; do [[ $a == --allow-partial ]] && partial=1; done

shards=()
if [[ -n ${TRUTHSIM_SHARDS:-} ]]; then
  [[ $TRUTHSIM_SHARDS =~ ^[0-9]+$ ]] && ((TRUTHSIM_SHARDS >= 1)) ||
    die 2 "TRUTHSIM_SHARDS must be a positive integer, not '$TRUTHSIM_SHARDS'"
  missing=()
  for ((i = 0; i < TRUTHSIM_SHARDS; i++)); do
    if [[ -e $outdir/shard-$i.mcap ]]; then shards+=("$outdir/shard-$i.mcap"); else missing+=("$i"); fi
  done
  if ((${#missing[@]} > 0)); then
    ((partial)) || die 2 "missing shard logs in $outdir for index(es) ${missing[*]} of $TRUTHSIM_SHARDS: \
rerun them (examples/slurm/resume.sh $outdir) or merge with --allow-partial"
    echo "truthsim-merge: --allow-partial: shards ${missing[*]} are missing, the log will be marked partial"
  fi
else
  # Index order (shard-10 after shard-9), whatever the glob's order.
  while IFS= read -r f; do shards+=("$outdir/$f"); done < <(
    find "$outdir" -maxdepth 1 -name 'shard-*.mcap' -printf '%f\n' | sort -t- -k2,2n
  )
fi
((${#shards[@]} > 0)) || die 2 "no shard logs (shard-*.mcap) in $outdir"

out=$outdir/merged.mcap
part=$outdir/.merged.${SLURM_JOB_ID:-$$}.partial.mcap
trap 'exit 143' TERM
trap 'exit 130' INT

echo "truthsim-merge: merging ${#shards[@]} shard log(s) into $out"
rc=0
"$TRUTHSIM" merge "${shards[@]}" --out "$part" "$@" || rc=$?
if ((rc == 0 || rc == 1)); then
  [[ -s $part ]] || die 3 "truthsim merge exited $rc but wrote no log at $part"
  mv -f "$part" "$out"
  echo "truthsim-merge: wrote $out (exit $rc: $( ((rc == 0)) && echo accepted || echo rejected))"
fi
exit "$rc"
