env:
  name: button-press-topdown-v3
  benchmark:
  - button-press-topdown-v3
  protocol: paper
  goals: fixed
  max_episode_steps: 150
  reward_function_version: v2
  one_hot: false
  normalize_reward: false
  vector_strategy: sync
model:
  arch: mtsac
  hidden_dim: 256
  num_layers: 2
  one_hot_task_id: false
algo:
  gamma: 0.99
  tau: 0.005
  tau_encoder: 0.05
  actor_lr: 0.001
  critic_lr: 0.001
  alpha_lr: 0.001
  alpha_init: 0.1
  alpha_loss_form: alpha
  target_entropy: auto
  loss_function: l2
  update_order: sequential
  batch_size: 128
  buffer_size: 1000000
  buffer_storage: tensor
  sampler: task_balanced
  init_random_steps: 1500
  random_phase_burst: false
  utd_ratio: 1.0
  env_steps_per_batch: 1
  compile: false
  cudagraphs: false
  compile_warmup: 1
collector:
  kind: serial
  num_workers: 1
  weight_sync_every: 1
logger:
  backend: csv
  mode: offline
  project: ptsl_torchrl
  entity: null
  group: null
  log_every: 1500
preset: single_task_sanity_small_mtsac
seed: 1
device: cpu
total_steps: 80000
eval_every: 1500
checkpoint_every: 15000
eval_episodes: 10
resume: auto
time_budget_s: 900
stop_at_success: null
progress: false
threads: 1
run_name: single_task_sanity_small_mtsac__button-press-topdown-v3__s1
run_dir: runs/single_task/small/button-press-topdown-v3_s1
sweep_name: null
sweep_dir: null
