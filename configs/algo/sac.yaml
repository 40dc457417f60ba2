# Multi-task SAC with one temperature per task (the PTSL paper's code settings).
gamma: 0.99
# Target-network rates: Q trunks, and the critic's state encoders (CARE, Soft-Mod).
tau: 0.005
tau_encoder: 0.05
actor_lr: 3.0e-4
critic_lr: 3.0e-4
alpha_lr: 3.0e-4
alpha_init: 1.0
# "alpha": the reference's mean(alpha * (-log pi - H)); "log_alpha": TorchRL's form.
alpha_loss_form: alpha
target_entropy: auto
loss_function: l2
# "sequential": critic step, then actor with the new critic, then alpha (reference order).
update_order: sequential
batch_size: 1280
buffer_size: 1_000_000
# "tensor" (in memory) or "memmap" (on disk, under the run dir).
buffer_storage: tensor
# "task_balanced" (equal count per task, task-major) or "uniform".
sampler: task_balanced
# Uniform random actions for this many env steps per task before learning starts.
init_random_steps: 1500
# The reference does as many updates as random steps, in one burst, when learning starts.
random_phase_burst: false
# Gradient updates per vector-env step (update-to-data ratio).
utd_ratio: 1.0
# Vector-env steps per collector batch (updates are done after each batch).
env_steps_per_batch: 1
# torch.compile the whole update (losses, backward, the three Adam steps, the target update).
# Worth it on a GPU; on a small CPU the compile takes a minute and the update is not faster.
compile: false
# Record the update (compiled or not) into a CUDA graph and replay it (tensordict's
# CudaGraphModule): no per-kernel launch cost. Needs device=cuda; Adam is then capturable.
cudagraphs: false
# Eager updates before the compiled / graphed update takes over (ignored when both are off).
# They also create Adam's state, so the compiler sees it from its first call (no recompile).
# The one-time compile cost is logged once as time/compile_s.
compile_warmup: 1
