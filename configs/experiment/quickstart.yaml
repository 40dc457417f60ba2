# @package _global_
# The quickstart (`make train`): MT-SAC learns three Meta-World v3 tasks together in under five
# minutes on a 2-core CPU. A small task set, each task's goal fixed for the run (drawn by the
# seed), 150-step episodes, v2 reward, one deterministic eval episode per task (with a fixed goal
# and a deterministic policy every episode is the same): a quickstart, not a paper result.
# It runs the whole pipeline: the batched env, TorchRL's collector and replay buffer, the
# per-task α SAC loss, evaluation, offline wandb + CSV logs and a checkpoint.
# Learning this fast takes the sanity values of single_task_sanity_fast_mtsac (α starts at 0.1,
# learning rates 1e-3); a 256x2 MT-SAC and 64 samples per task keep updates cheap.
# benchmarks/quickstart.sh checks it learns (docs/results/quickstart).
defaults:
  - override /env: single_task
  - override /model: mtsac

preset: quickstart_mtsac
env:
  name: quickstart3
  benchmark: [reach-v3, button-press-v3, handle-press-v3]
total_steps: 12000
eval_every: 1000
checkpoint_every: 3000
eval_episodes: 1
# a slower machine stops early (with a last evaluation) rather than run past five minutes
time_budget_s: 270
# networks this small gain little from a second thread, and lose much when the cores are busy
threads: 1
model:
  hidden_dim: 256
  num_layers: 2
algo:
  batch_size: 192
  init_random_steps: 1500
  alpha_init: 0.1
  actor_lr: 1.0e-3
  critic_lr: 1.0e-3
  alpha_lr: 1.0e-3
logger:
  log_every: 500
