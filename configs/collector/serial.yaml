# The batched env (sub-env i = task i) is stepped in the main process, between update rounds.
# Resume is exact. num_workers and weight_sync_every are not used.
kind: serial
num_workers: 1
weight_sync_every: 1
