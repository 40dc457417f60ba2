# @package _global_
# CPU learning check: CARE+PTSL (care_ptsl_mt10_v3 shape, 1.87 M parameters counted the paper's way) on all 10 MT10 tasks,
# Meta-World+ protocol (resampled goals, 500-step episodes, v2 reward).
# Budget: 30,000 env steps per task (300,000 transitions), 14,250 updates (update-to-data
# ratio 0.5 after 1,500 random steps) at batch 320 (32 per task).
# benchmarks/cpu_learning.sh runs it for 3 seeds and writes the report.
defaults:
  - override /env: mt10
  - override /model: care_ptsl

preset: cpu_smoke_care_ptsl
total_steps: 30000
eval_every: 6000
checkpoint_every: 6000
# 10 of each task's 50 goals per evaluation (all 50 cost ≈4 min of CPU each time)
eval_episodes: 10
model:
  hidden_dim: 324
  ptsl_dim: 50
  num_layers: 3
  shared_projection: true
  residual: none
algo:
  batch_size: 320
  utd_ratio: 0.5
  init_random_steps: 1500
logger:
  log_every: 1500
