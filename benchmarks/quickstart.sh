#!/usr/bin/env bash
# The quickstart's learning check: runs `make train` (configs/experiment/quickstart.yaml) once per
# seed, one run at a time on the whole machine as a newcomer would, times each from the command
# to its end, then reports the curves, the first step at which two of the three tasks succeed (mean
# success >= 0.66) and the final per-task success under docs/results/quickstart.
#
#   bash benchmarks/quickstart.sh               # seeds 1 2 3
#   SEEDS="4 5" bash benchmarks/quickstart.sh
#
# Runs go to $RUNS (kept out of git); each run's CSV logs and metadata are copied to
# $REPORT/runs so that the report can be regenerated without rerunning.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
SEEDS=${SEEDS:-"1 2 3"}
RUNS=${RUNS:-runs/quickstart}
REPORT=${REPORT:-docs/results/quickstart}
mkdir -p "$RUNS" "$REPORT/runs"
make -s install  # the install is not timed
for seed in $SEEDS; do
  dir="$RUNS/s$seed"
  rm -rf "$dir"
  start=$(date +%s)
  make -s train ARGS="seed=$seed run_dir=$dir progress=false" > "$dir.log" 2>&1 \
    || echo "seed $seed failed: see $dir.log"
  wall=$(( $(date +%s) - start ))
  last=$(tail -n 1 "$dir.log")
  echo "seed $seed: $wall s: $last"
  mkdir -p "$REPORT/runs/s$seed"
  printf '%s\t%s\n' "$wall" "$last" > "$REPORT/runs/s$seed/wall_time.tsv"
  bash benchmarks/keep_logs.sh "$dir" "$REPORT/runs/s$seed"
done
"$PY" recipes/report.py "$REPORT/runs" --out "$REPORT" --steps 0,3000,6000,final --threshold 0.66
times="$REPORT/wall_times.md"
{
  echo "Wall time of \`make train\` per seed, from the command to its end (machine: $(uname -m), $(nproc) CPUs)."
  echo
  echo '| seed | seconds | last line printed |'
  echo '|---|---:|---|'
  for f in "$REPORT"/runs/s*/wall_time.tsv; do
    seed=$(basename "$(dirname "$f")"); IFS=$'\t' read -r wall last < "$f"
    echo "| ${seed#s} | $wall | $last |"
  done
} > "$times"
echo "report: $REPORT/report.md, wall times: $times"
