# A sweep's jobs as local processes through submitit (hydra-submitit-launcher, in the `sweeps`
# extra), handled as on SLURM: SIGUSR2 30 s before timeout_min (submitit's local default), then
# the run writes its checkpoint at the end of its episode, submitit restarts the job and it
# continues from that checkpoint (sweep jobs are resume: auto), up to 3 times. Hydra checks this
# file against the plugin's schema of the same name (LocalQueueConf): only its keys are allowed.
#   python recipes/train.py -m hydra/launcher=submitit_local +experiment=... seed=1,2
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60
cpus_per_task: null
gpus_per_node: null
tasks_per_node: 1
mem_gb: null
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
