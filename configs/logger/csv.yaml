# CSV log only (always written, under <run_dir>/csv).
backend: csv
mode: offline
project: ptsl_torchrl
entity: null
# The wandb group: the sweep's name in a sweep (-m), else none.
group: ${if_sweep:${sweep_name},null}
log_every: 1_000
