# wandb (offline unless mode: online; `wandb sync <run_dir>/wandb/offline-run-*` uploads later),
# plus the CSV log that is always written.
backend: wandb
mode: offline
project: ptsl_torchrl
entity: null
# The wandb group: the sweep's name in a sweep (-m), else none.
group: ${if_sweep:${sweep_name},null}
# Log training losses every this many env steps per task.
log_every: 1_000
