#!/usr/bin/env bash
# Copies what the report needs of every run in a folder (benchmarks/keep_logs.sh for each) into
# DEST/<run name>. A folder without run_meta.json (a run that failed before its start) is skipped.
#
#   bash benchmarks/keep_all_logs.sh runs/cpu_smoke/paper docs/results/cpu_smoke_paper/runs
set -euo pipefail
runs=${1:?usage: keep_all_logs.sh RUNS_DIR DEST}
dest=${2:?usage: keep_all_logs.sh RUNS_DIR DEST}
for dir in "$runs"/*/; do
  if [ -f "$dir/run_meta.json" ]; then
    bash "$(dirname "$0")/keep_logs.sh" "$dir" "$dest/$(basename "$dir")"
  fi
done
