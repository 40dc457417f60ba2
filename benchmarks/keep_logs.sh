#!/usr/bin/env bash
# Copies what the report needs of one run (metadata, config, CSV logs: a few hundred kB) into
# a folder kept in git, so that the report can be regenerated without rerunning.
#
#   bash benchmarks/keep_logs.sh runs/quickstart_mtsac__quickstart3__s1 docs/results/quickstart/runs/s1
set -euo pipefail
src=${1:?usage: keep_logs.sh RUN_DIR DEST}
dest=${2:?usage: keep_logs.sh RUN_DIR DEST}
for f in run_meta.json config.yaml csv; do
  [ -e "$src/$f" ] || { echo "keep_logs.sh: $src has no $f: not a run directory" >&2; exit 1; }
done
mkdir -p "$dest"
cp "$src/run_meta.json" "$src/config.yaml" "$dest/"
rm -rf "$dest/csv" && cp -r "$src/csv" "$dest/csv"
