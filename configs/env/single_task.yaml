# One Meta-World v3 task (or a short list of tasks) for sanity checks: one goal drawn per seed and
# kept for the run, 150-step episodes, v2 reward (raw), deterministic evaluation on the training
# goal. Choose the task(s) on the command line: env.benchmark=[reach-v3] env.name=reach-v3
name: reach-v3
benchmark: [reach-v3]
protocol: paper
goals: fixed
max_episode_steps: 150
reward_function_version: v2
one_hot: false
normalize_reward: false
vector_strategy: sync
