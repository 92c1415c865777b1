#!/usr/bin/env bash
# Digests of the logs of every shipped scenario (built-ins, must-fail variants, bench
# scenarios), for comparing two builds: one line per scenario with the sha256 of the file, of
# its data messages sorted and of its metadata and attachments sorted
# (`examples/log_messages.rs`), so a change of write order alone shows in the file column only.
#
#   tools/log-digest.sh [TRUTHSIM_BINARY] > digests.txt
#
# Runs are fixed (300 runs, 2 kept, 2 threads) so the whole set takes well under a minute.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:-target/release/truthsim}
cargo build --release --quiet --example log_messages 2>/dev/null || cargo build --release --example log_messages
dump=target/release/examples/log_messages
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
scenarios=$("$bin" scenarios | awk '{print $1}')
for s in $scenarios scenarios/must-fail/*.toml benches/scenarios/*.toml; do
  out="$tmp/log.mcap"
  rc=0
  "$bin" run "$s" --runs 300 --keep-runs 2 --threads 2 --quiet --out "$out" || rc=$?
  file=$(sha256sum "$out" | cut -c1-16)
  msgs=$("$dump" "$out" | grep '^message ' | LC_ALL=C sort | sha256sum | cut -c1-16)
  meta=$("$dump" "$out" | grep -v '^message ' | LC_ALL=C sort | sha256sum | cut -c1-16)
  printf '%-60s rc=%s file=%s messages=%s metadata=%s\n' "$s" "$rc" "$file" "$msgs" "$meta"
  rm -f "$out"
done
