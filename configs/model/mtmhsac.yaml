# MT-MH-SAC: a shared MLP trunk with per-task last layers.
# Keys are the keyword arguments of make_mtmhsac_networks.

arch: mtmhsac
hidden_dim: 400
num_layers: 3
task_layers: 1
