"""Meta-World environments as batched TorchRL envs."""

from ptsl_torchrl.envs.metaworld import (
    BENCHMARKS,
    GOAL_MODES,
    AddTaskId,
    MetaWorldEnv,
    MetaWorldTransformedEnv,
    action_spec_unbatched,
    benchmark_task_names,
    make_metaworld_env,
)
from ptsl_torchrl.envs.transforms import RunningRewardNorm

__all__ = [
    "BENCHMARKS",
    "GOAL_MODES",
    "AddTaskId",
    "MetaWorldEnv",
    "MetaWorldTransformedEnv",
    "RunningRewardNorm",
    "action_spec_unbatched",
    "benchmark_task_names",
    "make_metaworld_env",
]
