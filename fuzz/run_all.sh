#!/usr/bin/env bash
# Runs every fuzz target for MINUTES (default 10) each, two at a time (one core each), then
# minimizes the corpora into fuzz/corpus/ (replayed by tests/fuzz_corpora.rs). Crashes land
# in fuzz/artifacts/<target>/: copy a reproducer to fuzz/regressions/<target>/ once fixed.
# Needs: rustup toolchain nightly, cargo install cargo-fuzz.
set -euo pipefail
cd "$(dirname "$0")"
minutes=${1:-10}
targets=(c_abi_infer frame_header rig_toml nuscenes_tables ros_yaml ros_messages)
cargo +nightly fuzz build
run() {
  local t=$1 rc=0
  mkdir -p "corpus/$t"
  cargo +nightly fuzz run "$t" "corpus/$t" -- -max_total_time=$((minutes * 60)) \
    -timeout=30 -rss_limit_mb=4096 -print_final_stats=1 > "logs/$t.log" 2>&1 || rc=$?
  echo "$t: exit $rc — $(grep -E '^stat::number_of_executed_units' "logs/$t.log" | awk '{print $2}') runs"
}
mkdir -p logs
for ((i = 0; i < ${#targets[@]}; i += 2)); do
  run "${targets[i]}" &
  if ((i + 1 < ${#targets[@]})); then run "${targets[i + 1]}" & fi
  wait
done
for t in "${targets[@]}"; do
  cargo +nightly fuzz cmin "$t" "corpus/$t" > "logs/$t.cmin.log" 2>&1
  echo "$t: $(ls "corpus/$t" | wc -l) corpus files after cmin"
done
