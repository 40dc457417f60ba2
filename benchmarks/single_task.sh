#!/usr/bin/env bash
# Single-task SAC sanity suite: MT-SAC on single Meta-World v3 tasks (one goal fixed per seed,
# 150-step episodes, v2 reward, 10 deterministic eval episodes), 3 seeds each; then CARE+PTSL on
# the same tasks as one multi-task benchmark; then the report (curves, steps to success >= 0.9,
# final success, wall time, alpha and entropy) under docs/results/.
#
#   bash benchmarks/single_task.sh                        # every task, 2 runs at a time
#   PRESET=single_task_sanity_mtsac bash benchmarks/single_task.sh
#   TASKS="reach-v3" SEEDS="1" JOBS=1 bash benchmarks/single_task.sh
#   PRESET=single_task_sanity_fast_mtsac MULTI_PRESET=single_task_sanity_fast_care_ptsl \
#     STEPS_reach_v3=9000 STEPS_window_open_v3=24000 bash benchmarks/single_task.sh
#
# Each run uses one thread (JOBS runs share the cores). Runs go to $RUNS (kept out of git; a
# stopped run is continued from its checkpoint, a finished one is left as it is), the report to
# $REPORT; each run's CSV logs and metadata are copied to $REPORT/runs/$PRESET so that the
# report can be regenerated without rerunning.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PRESET=${PRESET:-single_task_mtsac}
MULTI_PRESET=${MULTI_PRESET:-single_task_care_ptsl}  # CARE+PTSL on the TASKS together
TASKS=${TASKS:-"reach-v3 drawer-close-v3 button-press-topdown-v3 window-open-v3"}
SEEDS=${SEEDS:-"1 2 3"}
JOBS=${JOBS:-2}
MULTI=${MULTI:-1}
MULTI_STEPS=${MULTI_STEPS:-30000}  # env steps per task of the CARE+PTSL runs
MULTI_TIME_S=${MULTI_TIME_S:-900}  # and their wall-time limit: 15 minutes of one core
RUNS=${RUNS:-runs/single_task/$PRESET}
REPORT=${REPORT:-docs/results/single_task}
EXTRA=${EXTRA:-}
# Env steps per task of each task's runs (the budget; STEPS_<task>=N overrides, with - as _).
declare -A STEPS=([reach-v3]=12000 [drawer-close-v3]=15000 [button-press-topdown-v3]=15000
                  [window-open-v3]=30000)
mkdir -p "$RUNS"

run() {  # run <name> <overrides...>
  local name=$1; shift
  local dir="$RUNS/$name"
  "$PY" recipes/train.py "$@" "run_dir=$dir" logger=csv progress=false threads=1 \
    resume=auto $EXTRA > "$dir.log" 2>&1 || echo "run $name ended with exit code $?: see $dir.log"
  echo "$name: $(tail -n 1 "$dir.log")"
}

start=$(date +%s)
for task in $TASKS; do
  for seed in $SEEDS; do
    var="STEPS_${task//-/_}"
    steps=${!var:-${STEPS[$task]:-30000}}
    run "${task}_s${seed}" "+experiment=$PRESET" "env.benchmark=[$task]" "env.name=$task" \
      "seed=$seed" "total_steps=$steps" &
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do sleep 5; done
  done
done
if [ "$MULTI" = 1 ]; then
  list=$(echo $TASKS | tr ' ' ',')
  for seed in $SEEDS; do
    run "multi_s${seed}" "+experiment=$MULTI_PRESET" "env.benchmark=[$list]" "seed=$seed" \
      "total_steps=$MULTI_STEPS" "time_budget_s=$MULTI_TIME_S" &
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do sleep 5; done
  done
fi
wait
echo "all runs done in $(( $(date +%s) - start )) s"

bash benchmarks/keep_all_logs.sh "$RUNS" "$REPORT/runs/$PRESET"
"$PY" recipes/report.py "$REPORT/runs" --out "$REPORT" --steps 0,3000,6000,final --threshold 0.9
echo "report: $REPORT/report.md"
