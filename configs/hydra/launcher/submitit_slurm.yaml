# A sweep's jobs as a SLURM job array through submitit (hydra-submitit-launcher, in the
# `sweeps` extra). Every key can be overridden: hydra.launcher.partition=gpu
# hydra.launcher.timeout_min=2880 ... SLURM sends SIGUSR2 signal_delay_s before the time limit
# (#SBATCH --signal=USR2@...): the run finishes its episode, writes its checkpoint, and submitit
# requeues the job, which continues from that checkpoint (sweep jobs are resume: auto), up to
# max_num_timeout times. Set signal_delay_s above the time of one episode plus a checkpoint.
# Hydra checks this file against the plugin's schema of the same name (SlurmQueueConf).
#   python recipes/train.py -m hydra/launcher=submitit_slurm hydra.launcher.partition=gpu \
#       device=cuda +experiment=care_ptsl_mt10_mwplus,mtsac_matched_mt10_mwplus seed=1,2,3
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
partition: null
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
# Minutes per job (each requeue gets this again).
timeout_min: 1440
signal_delay_s: 300
max_num_timeout: 20
nodes: 1
tasks_per_node: 1
name: ptsl_${hydra.job.name}
stderr_to_stdout: false
account: null
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
# Extra #SBATCH options, e.g. {mail-type: END}; commands run before the job (setup: [module
# load cuda]); at most this many jobs of the array at once.
additional_parameters: {}
setup: null
array_parallelism: 256
