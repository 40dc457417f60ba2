# Defaults of recipes/train.py. One group per axis of change; paper presets in experiment/.
defaults:
  - env: mt10
  - model: care_ptsl
  - algo: sac
  - logger: wandb
  - override hydra/job_logging: stdout
  - _self_

# Label of the method in run names and reports (presets set it).
preset: ${model.arch}
seed: 1
device: cpu
# Env steps per task (one vector-env step = one transition of every task).
total_steps: 200_000
# Evaluate / checkpoint every this many env steps per task (0: never). Step 0 is always
# evaluated (the untrained policy). Checkpoint steps must be multiples of the episode length.
eval_every: 30_000
checkpoint_every: 30_000
# Episodes per task at each evaluation; null: the protocol's (paper 1, Meta-World+ 50).
eval_episodes: null
# Continue a run: true (this run_dir's checkpoint) or a checkpoint path.
resume: false
# Stop after this many seconds of wall time, with a last evaluation. null: no limit.
time_budget_s: null
progress: true
threads: null
run_name: ${preset}__${env.name}__s${seed}
run_dir: runs/${run_name}

# The run writes only into run_dir, and only once the whole config has been checked: Hydra
# itself writes no file (no .hydra/ folder, console logging only).
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
