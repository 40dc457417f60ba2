#!/usr/bin/env bash
# CPU learning check: CARE+PTSL and MT-SAC on MT10 (cpu_smoke presets), 3 seeds each, then
# the report (curves with CI bands, IQM and mean with 95 % stratified-bootstrap CIs, per-task
# success, alpha and entropy, wall time) under docs/results/.
#
#   bash benchmarks/cpu_learning.sh                        # paper protocol, 2 runs at a time
#   TOTAL_STEPS=60000 bash benchmarks/cpu_learning.sh      # continue every run to 60k steps
#   PROTOCOL=mwplus JOBS=1 bash benchmarks/cpu_learning.sh
#
# The presets' budget: 30,000 env steps per task, batch 320, update-to-data ratio 0.5 (see
# configs/experiment/cpu_smoke_*). Runs go to $RUNS (kept out of git). A stopped run continues
# from its checkpoint, and a run that reached an earlier TOTAL_STEPS continues to the new one.
# Each run's CSV logs and metadata are copied to $REPORT/runs so that the report can be
# regenerated without rerunning.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PROTOCOL=${PROTOCOL:-paper}
SEEDS=${SEEDS:-"1 2 3"}
METHODS=${METHODS:-"care_ptsl mtsac"}
JOBS=${JOBS:-2}
TOTAL_STEPS=${TOTAL_STEPS:-30000}
RUNS=${RUNS:-runs/cpu_smoke/$PROTOCOL}
REPORT=${REPORT:-docs/results/cpu_smoke_$PROTOCOL}
STEPS=${STEPS:-0,15000,final}  # the report's budgets (env steps per task)
EXTRA=${EXTRA:-}
mkdir -p "$RUNS"

run() {  # run <method> <seed>
  local name="$1_s$2"
  local dir="$RUNS/$name"
  # One thread per run: $JOBS runs share the machine's cores.
  "$PY" recipes/train.py "+experiment=cpu_smoke_$1_$PROTOCOL" "seed=$2" "run_dir=$dir" \
    "total_steps=$TOTAL_STEPS" logger=csv progress=false \
    threads=$(( $(nproc) / JOBS > 0 ? $(nproc) / JOBS : 1 )) resume=auto $EXTRA \
    >> "$dir.log" 2>&1 || echo "run $name ended with exit code $?: see $dir.log"
  echo "$name: $(tail -n 1 "$dir.log")"
}

start=$(date +%s)
# Seeds outside, methods inside: if the machine is stopped early, every method has its seeds
# 1..k rather than some methods none.
for seed in $SEEDS; do
  for method in $METHODS; do
    run "$method" "$seed" &
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do sleep 5; done
  done
done
wait
echo "all runs done in $(( $(date +%s) - start )) s"

bash benchmarks/keep_all_logs.sh "$RUNS" "$REPORT/runs"
"$PY" recipes/report.py "$REPORT/runs" --out "$REPORT" --steps "$STEPS"
echo "report: $REPORT/report.md"
