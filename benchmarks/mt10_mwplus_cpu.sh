#!/usr/bin/env bash
# MT10 under the Meta-World+ protocol (resampled goals, 500-step episodes, v2 reward) on CPU:
# CARE+PTSL, PTSL, CARE and MT-SAC at the same parameter budget, 3 seeds each, with one
# CPU budget for every method; then the report (curves with CI bands, IQM and mean with 95 %
# stratified-bootstrap CIs, per-task success, alpha and entropy, wall time) under docs/results/.
#
#   bash benchmarks/mt10_mwplus_cpu.sh                     # 2 runs at a time, one thread each
#   VARIANT=fast bash benchmarks/mt10_mwplus_cpu.sh        # the labelled variant below
#   TOTAL_STEPS=30000 bash benchmarks/mt10_mwplus_cpu.sh   # continue every run to 30k steps
#   METHODS="mtsac_matched" SEEDS="1" JOBS=1 bash benchmarks/mt10_mwplus_cpu.sh
#
# The methods run their paper presets (<method>_mt10_mwplus: architecture and SAC values
# unchanged). VARIANT=fast changes two SAC values for every method, as the single-task
# sanity presets do: alpha from 0.1 (presets: 1.0) and learning rates 1e-3 (presets: 3e-4),
# which shorten the temperature phase. The budget below differs from the presets, the same
# for all methods and both variants:
#   total_steps    env steps per task ($TOTAL_STEPS)
#   batch 320      32 transitions per task (the presets: 1280)
#   utd_ratio 0.5  one update every 2 vector-env steps (the presets: 1.0)
#   eval           the first 10 of each task's 50 goals, every $EVAL_EVERY steps (presets: all 50)
# Runs go to $RUNS (kept out of git). A stopped run continues from its checkpoint, and a run
# that reached an earlier TOTAL_STEPS continues to the new one. Each run's CSV logs and
# metadata are copied to $REPORT/runs so that the report can be regenerated without rerunning.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
METHODS=${METHODS:-"care_ptsl ptsl care mtsac_matched"}
SEEDS=${SEEDS:-"1 2 3"}
JOBS=${JOBS:-2}
VARIANT=${VARIANT:-preset}
TOTAL_STEPS=${TOTAL_STEPS:-12000}
EVAL_EVERY=${EVAL_EVERY:-3000}
RUNS=${RUNS:-runs/mt10_mwplus_cpu/$VARIANT}
REPORT=${REPORT:-docs/results/mt10_mwplus_cpu_$VARIANT}
STEPS=${STEPS:-0,6000,final}  # the report's budgets (env steps per task)
EXTRA=${EXTRA:-}
case $VARIANT in
  preset) SAC="" LABEL="" ;;
  fast) SAC="algo.alpha_init=0.1 algo.actor_lr=1e-3 algo.critic_lr=1e-3 algo.alpha_lr=1e-3"
        LABEL=_fast ;;  # the method's name in the logs and the report: <preset>_fast
  *) echo "VARIANT must be preset or fast, not '$VARIANT'" >&2; exit 2 ;;
esac
mkdir -p "$RUNS"

run() {  # run <method> <seed>
  local name="$1_s$2"
  local dir="$RUNS/$name"
  "$PY" recipes/train.py "+experiment=$1_mt10_mwplus" "preset=$1_mt10_mwplus$LABEL" \
    "seed=$2" "run_dir=$dir" \
    "total_steps=$TOTAL_STEPS" algo.batch_size=320 algo.utd_ratio=0.5 \
    "eval_every=$EVAL_EVERY" eval_episodes=10 "checkpoint_every=$EVAL_EVERY" \
    logger=csv logger.log_every=1000 progress=false threads=1 resume=auto $SAC $EXTRA \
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
