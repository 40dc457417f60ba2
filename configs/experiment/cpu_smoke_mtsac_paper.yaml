# @package _global_
# CPU learning check: MT-SAC (mtsac_mt10_v3 shape, 400x3) on all 10 MT10 tasks,
# PTSL paper protocol (fixed goals, 150-step episodes, v1 reward normalised as the reference does; 1 eval episode/task).
# Budget: 30,000 env steps per task (300,000 transitions), 14,250 updates (update-to-data
# ratio 0.5 after 1,500 random steps) at batch 320 (32 per task).
# benchmarks/cpu_learning.sh runs it for 3 seeds and writes the report.
defaults:
  - override /env: mt10_paper
  - override /model: mtsac

preset: cpu_smoke_mtsac
total_steps: 30000
eval_every: 3000
checkpoint_every: 6000
eval_episodes: null
model:
  hidden_dim: 400
  num_layers: 3
algo:
  batch_size: 320
  utd_ratio: 0.5
  init_random_steps: 1500
logger:
  log_every: 1500
