# @package _global_
# CARE+PTSL (the care_ptsl_mt10 v3 shape: 324 wide, PTSL rank 50, 3 layers) on the single-task
# sanity suite's tasks trained together as one benchmark, with the single-task settings (goal
# fixed per seed, 150-step episodes, v2 reward, 10 deterministic eval episodes) and the same
# per-task batch as single_task_mtsac (128 per task). benchmarks/single_task.sh runs it.
defaults:
  - override /env: single_task
  - override /model: care_ptsl

preset: single_task_care_ptsl
env:
  name: sanity4
  benchmark: [reach-v3, drawer-close-v3, button-press-topdown-v3, window-open-v3]
total_steps: 30000
eval_every: 1500
checkpoint_every: 15000
eval_episodes: 10
model:
  hidden_dim: 324
  ptsl_dim: 50
  num_layers: 3
  shared_projection: true
  residual: none
algo:
  batch_size: 512
  init_random_steps: 1500
logger:
  log_every: 1500
