#!/usr/bin/env bash
# GPU check, sized to finish within 10 minutes on a one-GPU machine (16 cores):
#   1. install the package (offline from a wheel folder when the machine has no network);
#   2. time the training loop end to end (benchmarks/train_throughput.py) on MT10: CARE+PTSL
#      and MT-SAC, serial and async collection (8 workers), eager and compiled + CUDA-graph
#      update, in paired rounds while the MT10 time allows;
#   3. the same on MT50 (its env construction costs ≈50 s serially): async collection only
#      (15 workers), eager and compiled + CUDA graph;
#   4. write the JSON and markdown results under $OUT (default: $OUT if set, else runs/gpu),
#      after every run, so that a step cut short by its time limit keeps what it measured.
#
#   bash benchmarks/gpu_run.sh                      # results in $OUT, or runs/gpu
#   OUT=gpu_out bash benchmarks/gpu_run.sh
#   # a machine without network: fetch the wheels first on one that has it (see below), then
#   WHEELS=.whl OUT=gpu_out bash benchmarks/gpu_run.sh
#   # CPU dry run at a tiny size:
#   DEVICE=cpu UPDATES=eager TT_ARGS="--quick --tiny" MT10_ARGS="--workers 2" \
#     MT50_ARGS="--collectors async --workers-mt50 2" OUT=/tmp/gpu_dry bash benchmarks/gpu_run.sh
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
OUT=${OUT:-runs/gpu}
DEVICE=${DEVICE:-cuda}
UPDATES=${UPDATES:-eager cudagraphs}
# Whole-script limit; MT10 and MT50 get what is left of it after the install, in this ratio.
TOTAL_SECONDS=${TOTAL_SECONDS:-570}
MT10_SHARE=${MT10_SHARE:-60}
MT10_ARGS=${MT10_ARGS:---collectors serial async --workers 8 --rounds 3 --random-steps 150 --warmup-steps 20 --steps 200 --override algo.env_steps_per_batch=10}
MT50_ARGS=${MT50_ARGS:---collectors async --workers-mt50 15 --rounds 2 --random-steps 100 --warmup-steps 20 --steps 100 --override algo.env_steps_per_batch=10}
TT_ARGS=${TT_ARGS:-}
PY=${PY:-python3}
mkdir -p "$OUT"
start=$(date +%s)
log() { echo "[$(( $(date +%s) - start )) s] $*" | tee -a "$OUT/gpu_run.log"; }
left() { echo $(( TOTAL_SECONDS - ($(date +%s) - start) )); }

# ---- 1. install
if [ -n "${WHEELS:-}" ]; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --target /tmp/ptsl_site "$WHEELS"/*.whl \
    || { log "wheel install failed"; exit 1; }
  export PYTHONPATH="/tmp/ptsl_site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
elif ! "$PY" -c "import torchrl, metaworld, hydra" 2>/dev/null; then
  "$PY" -m pip install -q -e . || { log "install failed"; exit 1; }
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" WANDB_MODE=offline WANDB_SILENT=true MPLBACKEND=Agg
{
  echo "commit: $(git rev-parse HEAD 2>/dev/null || echo unknown)"
  echo "date: $(date -u)"
  echo "command: OUT=$OUT DEVICE=$DEVICE TOTAL_SECONDS=$TOTAL_SECONDS bash benchmarks/gpu_run.sh"
  nvidia-smi -L 2>/dev/null || echo "no nvidia-smi"
  nproc
  "$PY" -c "import torch, torchrl; print('torch', torch.__version__, 'torchrl', torchrl.__version__, 'cuda', torch.cuda.is_available())"
} > "$OUT/machine.txt" 2>&1
log "installed; $(tail -n 1 "$OUT/machine.txt")"

# One benchmark: each round runs every arm; no new round starts past 2/3 of its budget, and the
# limit (SIGTERM, then SIGKILL 20 s later) ends a round cut short, keeping the finished runs.
bench() {  # bench <MT10|MT50> <budget s> <benchmark arguments>
  local name=$1 budget=$2 lower
  lower=$(echo "$1" | tr '[:upper:]' '[:lower:]')
  shift 2
  # shellcheck disable=SC2086
  timeout -k 20 "$budget" "$PY" benchmarks/train_throughput.py --device "$DEVICE" \
    --benchmarks "$name" --methods care_ptsl mtsac --updates $UPDATES "$@" $TT_ARGS \
    --time-budget $(( budget * 2 / 3 )) --out "$OUT/train_throughput_$lower.json" \
    > "$OUT/train_throughput_$lower.log" 2>&1 \
    || log "$name benchmark ended with an error or its time limit (see train_throughput_$lower.log)"
  log "$name done: $(tail -n 1 "$OUT/train_throughput_$lower.log")"
}

# ---- 2. MT10
# shellcheck disable=SC2086
bench MT10 $(( $(left) * MT10_SHARE / 100 )) $MT10_ARGS

# ---- 3. MT50, with what is left
budget=$(( $(left) - 25 ))
if [ "$budget" -gt 60 ]; then
  # shellcheck disable=SC2086
  bench MT50 "$budget" $MT50_ARGS
else
  log "MT50 skipped: ${budget} s left"
fi

# ---- 4. results
for f in "$OUT"/train_throughput_mt*.md; do
  [ -f "$f" ] && { echo "## $(basename "$f" .md)"; cat "$f"; echo; }
done > "$OUT/results.md"
log "done: $OUT/results.md"
