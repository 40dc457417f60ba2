# @package _global_
# Sanity variant of single_task_mtsac with one value changed: the temperature α starts at 0.1
# instead of 1.0. With α at 1.0 and its learning rate at 3e-4 the policy stays near-uniform for
# the first several thousand updates (Adam moves log α by at most ≈3e-4 per update: 1.0 -> 0.1
# takes ≈7,700 updates), which is most of a 15-minute single-core budget. Everything else is
# the paper code's values. Not a paper preset: for checking that SAC learns.
defaults:
  - single_task_mtsac
  - _self_

preset: single_task_sanity_mtsac
algo:
  alpha_init: 0.1
