# @package _global_
# Single-task SAC sanity check: MT-SAC (the mtsac_mt10_v3 shape, 400x3) on one Meta-World v3
# task with its goal fixed per seed, 150-step episodes, v2 reward, 10 deterministic eval
# episodes. Hyper-parameters are the paper code's (configs/algo/sac.yaml: α starts at 1.0, all
# learning rates 3e-4), with MT10's per-task batch (1,280 / 10 = 128). benchmarks/single_task.sh
# runs it on reach, drawer-close, button-press-topdown and window-open with 3 seeds each.
#   python recipes/train.py +experiment=single_task_mtsac env.benchmark=[reach-v3] env.name=reach-v3
defaults:
  - override /env: single_task
  - override /model: mtsac

preset: single_task_mtsac
total_steps: 30000
eval_every: 1500
checkpoint_every: 15000
eval_episodes: 10
model:
  hidden_dim: 400
  num_layers: 3
algo:
  batch_size: 128
  init_random_steps: 1500
logger:
  log_every: 1500
