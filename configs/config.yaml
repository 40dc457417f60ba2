# Defaults of recipes/train.py. One group per axis of change; paper presets in experiment/.
defaults:
  - env: mt10
  - model: care_ptsl
  - algo: sac
  - collector: serial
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
# Continue a run: true (this run_dir's checkpoint), a checkpoint path, or auto (continue from
# this run_dir's checkpoint if there is one, else start). false refuses an existing run_dir.
# Sweep jobs (-m) default to auto, so that a requeued or re-launched job continues its run.
resume: ${if_sweep:auto,false}
# Stop after this many seconds of wall time, at the next episode boundary, with a last
# evaluation (and a checkpoint when checkpoint_every > 0). null: no limit.
time_budget_s: null
# End the run at the first evaluation whose success rate (mean over tasks) is at least this,
# after a checkpoint when checkpoint_every > 0. null: run to total_steps.
stop_at_success: null
progress: true
threads: null
run_name: ${preset}__${env.name}__s${seed}
# A single run writes runs/<run_name>; each job of a sweep (-m) writes <sweep_dir>/<run_name>.
run_dir: ${if_sweep:${sweep_dir},runs}/${run_name}
# A sweep (-m): its name (also the wandb group of its runs) and the folder of its runs. Set
# sweep_name to continue a sweep (resume is auto in sweeps). null in single runs.
sweep_name: ${if_sweep:${now:%Y-%m-%d_%H-%M-%S},null}
sweep_dir: ${if_sweep:sweeps/${sweep_name},null}

# The run writes only into run_dir, and only once the whole config has been checked: Hydra
# itself writes no file (no .hydra/ folder, console logging only). A sweep makes its sweep_dir
# (with Hydra's multirun.yaml); every job's run_dir is made by the run, inside it.
hydra:
  run:
    dir: .
  sweep:
    dir: ${sweep_dir}
    subdir: .
  output_subdir: null
  job:
    chdir: false
