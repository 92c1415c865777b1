#!/usr/bin/env bash
# The merge's own time and peak memory against the number of shards K (docs/distributed.md,
# docs/performance.md): for each K, runs the K shards of one ensemble (two at a time), then
# `truthsim merge` under /usr/bin/time, and checks the merged log against a single-machine run
# with examples/log_messages (every record but the run config's merged_from).
#
#   benches/merge_scaling.sh [SCENARIO] [RUNS] [K…]
#   (defaults: gauss_markov 256000 10 100 1000 — 1000 reduction blocks, so K = 1000 is one
#    block per shard)
#
# Needs target/release/truthsim and target/release/examples/log_messages
# (cargo build --release --bin truthsim --example log_messages). Prints one line per K:
#   K  shards_MB  merge_s  merge_peak_MB  identical
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
T=$repo/target/release/truthsim
LM=$repo/target/release/examples/log_messages
scenario=${1:-gauss_markov}
runs=${2:-256000}
shift $(($# >= 2 ? 2 : $#))
ks=("$@")
((${#ks[@]} > 0)) || ks=(10 100 1000)
work=$(mktemp -d "${TMPDIR:-/tmp}/truthsim-merge-scaling.XXXXXX")
trap 'rm -rf "$work"' EXIT

digest() { "$LM" "$1" | sed -E '/^metadata truthsim\.run_config /s/"merged_from": "(\\.|[^"\\])*"(, )?//' | LC_ALL=C sort | sha256sum; }

"$T" run "$scenario" --runs "$runs" --quiet --out "$work/single.mcap" || [[ $? == 1 ]]
ref=$(digest "$work/single.mcap")
printf '%6s %10s %9s %14s %10s\n' K shards_MB merge_s merge_peak_MB identical
for k in "${ks[@]}"; do
  d=$work/k$k
  mkdir -p "$d"
  seq 0 $((k - 1)) | xargs -P 2 -I{} sh -c \
    "'$T' run '$scenario' --runs '$runs' --quiet --threads 1 --shard {}/$k --out '$d/shard-{}.mcap' || [ \$? = 1 ]"
  mb=$(du -sm "$d" | cut -f1)
  rc=0
  /usr/bin/time -f '%e %M' -o "$d/time" "$T" merge "$d"/shard-*.mcap --quiet --out "$work/merged-$k.mcap" || rc=$?
  ((rc == 0 || rc == 1)) || { echo "merge of $k shards exited $rc" >&2; exit 1; }
  read -r secs kb <"$d/time"
  same=no
  [[ $(digest "$work/merged-$k.mcap") == "$ref" ]] && same=yes
  printf '%6s %10s %9s %14s %10s\n' "$k" "$mb" "$secs" "$((kb / 1024))" "$same"
  rm -rf "$d" "$work/merged-$k.mcap"
done
