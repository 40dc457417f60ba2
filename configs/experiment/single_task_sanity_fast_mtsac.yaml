# @package _global_
# Sanity variant of single_task_mtsac with two changes: the temperature α starts at 0.1 instead
# of 1.0 (as single_task_sanity_mtsac), and the actor, critic and α learning rates are 1e-3
# instead of 3e-4. With α at 1.0 and Adam at 3e-4 the policy stays near-uniform for thousands
# of updates; with α at 0.1 and rates of 3e-4, reach-v3 still missed 0.9 in one seed of three by
# 12,000 steps (docs/results/single_task). Everything else is the paper code's values. Not a
# paper preset: for checking quickly that SAC learns (tests/test_learning.py trains with it).
defaults:
  - single_task_mtsac
  - _self_

preset: single_task_sanity_fast_mtsac
algo:
  alpha_init: 0.1
  actor_lr: 1.0e-3
  critic_lr: 1.0e-3
  alpha_lr: 1.0e-3
