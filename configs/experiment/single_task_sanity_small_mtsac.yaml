# @package _global_
# Sanity variant of single_task_sanity_fast_mtsac with one more change: a 256x2 network (the
# common SAC width and depth for continuous control) instead of MT-SAC's 400x3. It costs about a
# third of the update time at batch 128 on one CPU core, so a 15-minute run takes more than twice
# the env steps; button-press-topdown-v3 needs them (docs/results/single_task). Not a paper
# preset: for checking that SAC learns a task within 15 minutes of one core.
defaults:
  - single_task_sanity_fast_mtsac
  - _self_

preset: single_task_sanity_small_mtsac
model:
  hidden_dim: 256
  num_layers: 2
