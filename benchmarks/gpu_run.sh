#!/usr/bin/env bash
# GPU check, sized to finish within 10 minutes on a one-GPU machine:
#   1. install the package (offline from a wheel folder when the machine has no network);
#   2. time one full SAC update per architecture, eager and torch.compile'd;
#   3. time the module step (forward + backward of actor + twin critics) per architecture,
#      with the critics vmapped as SACLoss runs them, and split into fixed and per-row cost;
#   4. train CARE+PTSL on MT10 (paper protocol) for as many steps as fit in TRAIN_SECONDS;
#   5. write the logs and the results report (curve PNG, markdown, JSON) under $OUT.
#
#   OUT=gpu_out bash benchmarks/gpu_run.sh
#   # a machine without network: fetch the wheels first on one that has it (see below), then
#   WHEELS=.whl OUT=gpu_out bash benchmarks/gpu_run.sh
#   # CPU dry run with a tiny budget:
#   DEVICE=cpu TRAIN_SECONDS=20 BENCH_ARGS="--quick --presets mtsac_mt10_v3" \
#     MODULE_ARGS="--quick --benchmarks MT10 --families care_ptsl --batch-size 100" \
#     ENV_STRATEGY=sync OUT=/tmp/gpu_dry bash benchmarks/gpu_run.sh
#
# Wheels for a Python 3.12 machine that already has torch (all deps but torch):
#   python3 -m pip download --only-binary=:all: --python-version 3.12 \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d .whl \
#     torchrl==0.15.0 "tensordict>=0.15,<0.16" metaworld==3.1.1 "mujoco>=3.3,<3.4" \
#     gymnasium==1.4.0 "wandb>=0.31,<0.32" hydra-core==1.3.2 tqdm matplotlib \
#     "arch>=5.3.1,<8" "pandas>=2.2,<3" seaborn absl-py scipy
#   python3 -m pip wheel --no-deps -w .whl rliable==1.2.0   # rliable has no wheel on PyPI
#   (then delete the torch/nvidia/triton wheels pip pulled in as dependencies)
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu_out}
DEVICE=${DEVICE:-cuda}
TRAIN_SECONDS=${TRAIN_SECONDS:-300}
ENV_STRATEGY=${ENV_STRATEGY:-async}
COMPILE=${COMPILE:-true}
BENCH_ARGS=${BENCH_ARGS:---quick --presets mtsac_mt10_v3 mtsac_matched_mt10_v3 care_ptsl_mt10_v3 ptsl_mt10_v3}
MODULE_ARGS=${MODULE_ARGS:---quick --split-batch 50}
PY=${PY:-python3}
mkdir -p "$OUT"
start=$(date +%s)
log() { echo "[$(( $(date +%s) - start )) s] $*" | tee -a "$OUT/gpu_run.log"; }

# ---- 1. install
if [ -n "${WHEELS:-}" ]; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --target /tmp/ptsl_site "$WHEELS"/*.whl \
    || { log "wheel install failed"; exit 1; }
  export PYTHONPATH="/tmp/ptsl_site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
elif ! "$PY" -c "import torchrl, metaworld, hydra, rliable" 2>/dev/null; then
  "$PY" -m pip install -q -e . || { log "install failed"; exit 1; }
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" WANDB_MODE=offline WANDB_SILENT=true MPLBACKEND=Agg
{
  echo "commit: $(git rev-parse HEAD 2>/dev/null || echo unknown)"
  echo "date: $(date -u)"
  echo "command: OUT=$OUT DEVICE=$DEVICE TRAIN_SECONDS=$TRAIN_SECONDS bash benchmarks/gpu_run.sh"
  nvidia-smi -L 2>/dev/null || echo "no nvidia-smi"
  "$PY" -c "import torch, torchrl; print('torch', torch.__version__, 'torchrl', torchrl.__version__, 'cuda', torch.cuda.is_available())"
} > "$OUT/machine.txt" 2>&1
log "installed; $(tail -n 1 "$OUT/machine.txt")"

# ---- 2. update timing, eager and compiled
compile_flag=""
[ "$COMPILE" = true ] && compile_flag="--compile"
"$PY" benchmarks/update_throughput.py --device "$DEVICE" $compile_flag $BENCH_ARGS \
  > "$OUT/update_throughput.txt" 2>&1 || log "update benchmark failed (see update_throughput.txt)"
log "update timing: $(tail -n 1 "$OUT/update_throughput.txt")"

# ---- 3. module step timing, critics vmapped (SACLoss's way) and called one after the other
"$PY" benchmarks/module_throughput.py --device "$DEVICE" $MODULE_ARGS \
  > "$OUT/module_throughput.txt" 2>&1 || log "module benchmark failed (see module_throughput.txt)"
log "module timing: $(tail -n 1 "$OUT/module_throughput.txt")"
"$PY" benchmarks/module_throughput.py --device "$DEVICE" $MODULE_ARGS --critics separate \
  > "$OUT/module_throughput_separate.txt" 2>&1 \
  || log "module benchmark failed (see module_throughput_separate.txt)"
log "module timing, separate critics: $(tail -n 1 "$OUT/module_throughput_separate.txt")"

# ---- 4. train CARE+PTSL, MT10, paper protocol, within the time budget
"$PY" recipes/train.py +experiment=care_ptsl_mt10_paper seed=1 "device=$DEVICE" \
  "env.vector_strategy=$ENV_STRATEGY" "algo.compile=$COMPILE" "time_budget_s=$TRAIN_SECONDS" \
  eval_every=3000 checkpoint_every=3000 logger=wandb progress=false \
  "run_dir=$OUT/runs/care_ptsl_mt10_paper_s1" > "$OUT/train.log" 2>&1 \
  || log "training failed (see train.log)"
log "training: $(tail -n 1 "$OUT/train.log")"

# ---- 5. report
"$PY" recipes/report.py "$OUT/runs" --out "$OUT/report" > "$OUT/report.log" 2>&1 \
  || log "report failed (see report.log)"
log "done: $OUT/report/report.md"
