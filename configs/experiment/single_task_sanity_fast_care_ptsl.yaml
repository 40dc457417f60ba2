# @package _global_
# single_task_care_ptsl (CARE+PTSL on the sanity suite's four tasks trained together) with the
# two changes of single_task_sanity_fast_mtsac: α starts at 0.1 instead of 1.0 and the actor,
# critic and α learning rates are 1e-3 instead of 3e-4. Not a paper preset: for comparing with
# single_task_sanity_fast_mtsac on the same tasks.
defaults:
  - single_task_care_ptsl
  - _self_

preset: single_task_sanity_fast_care_ptsl
algo:
  alpha_init: 0.1
  actor_lr: 1.0e-3
  critic_lr: 1.0e-3
  alpha_lr: 1.0e-3
