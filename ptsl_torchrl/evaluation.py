"""Evaluation of a multi-task policy on a batched Meta-World env.

A task's episode succeeds if Meta-World's ``success`` flag was 1 at *any* step of it (the
convention of Meta-World's own evaluation and of the PTSL code). Actions are deterministic
(``tanh(loc)`` for a TanhNormal actor).

Two protocols (:data:`PROTOCOLS`), both run on a *separate* eval env instance (reusing the
training env, as the PTSL code did at HEAD, corrupts the training episodes):

* ``"paper"``: one episode per task on the training goals; build the eval env with
  ``goals="fixed"`` and the training seed (:func:`make_eval_env` does this).
* ``"mwplus"``: the Meta-World+ protocol, one episode for each of the 50 goals of each task;
  the eval env uses ``goals="cycle"`` so that episode ``k`` runs goal ``k``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from ptsl_torchrl import keys
from ptsl_torchrl.envs import make_metaworld_env
from ptsl_torchrl.protocols import GOALS_PER_TASK

__all__ = ["GOALS_PER_TASK", "PROTOCOLS", "evaluate", "make_eval_env", "metrics_to_log"]

PROTOCOLS = ("paper", "mwplus")


def make_eval_env(
    benchmark: str | Sequence[str],
    *,
    protocol: Literal["paper", "mwplus"],
    seed: int,
    max_episode_steps: int,
    reward_function_version: Literal["v1", "v2"],
    one_hot: bool = False,
    device: str | torch.device = "cpu",
) -> EnvBase:
    """A fresh eval env for ``protocol``; ``seed`` must be the training env's seed so that the
    paper protocol evaluates on the training goals."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is not allowed: expected one of {list(PROTOCOLS)}")
    return make_metaworld_env(
        benchmark,
        goals="fixed" if protocol == "paper" else "cycle",
        max_episode_steps=max_episode_steps,
        reward_function_version=reward_function_version,
        one_hot=one_hot,
        seed=seed,
        device=device,
    )


def default_episodes(protocol: str) -> int:
    """Episodes per task of a protocol: 1 (paper) or one per goal (Meta-World+)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is not allowed: expected one of {list(PROTOCOLS)}")
    return 1 if protocol == "paper" else GOALS_PER_TASK


@torch.no_grad()
def evaluate(
    policy: TensorDictModuleBase,
    env: EnvBase,
    *,
    episodes: int = 1,
    max_episode_steps: int,
) -> dict[str, Any]:
    """Run ``episodes`` deterministic episodes of every task, all tasks in one batch.

    Args:
        policy: a TensorDict policy reading the env's keys (``observation``, ``task_id``).
        env: a batched multi-task env (``batch_size == [T]``), not the training env.

    Keyword Args:
        episodes: episodes per task; each ``rollout`` starts with a reset, which moves the
            eval env's goal schedule on (same goal with ``goals="fixed"``, next goal with
            ``"cycle"``).
        max_episode_steps: the env's episode length.

    Returns:
        ``{"success_rate": float, "success": Tensor (T,), "return": Tensor (T,)}``: per-task
        success rate and undiscounted return averaged over episodes, and their task mean.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    num_tasks = env.batch_size.numel()
    success = torch.zeros(num_tasks)
    returns = torch.zeros(num_tasks)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td: TensorDictBase = env.rollout(
                max_episode_steps, policy, break_when_any_done=False, auto_cast_to_device=True
            )
            success += td[keys.NEXT, keys.SUCCESS].any(dim=-1).float().cpu()
            returns += td[keys.NEXT, keys.REWARD].sum(dim=(-2, -1)).float().cpu()
    success /= episodes
    returns /= episodes
    return {"success_rate": float(success.mean()), "success": success, "return": returns}


def metrics_to_log(result: dict[str, Any], task_names: Sequence[str]) -> dict[str, float]:
    """Flatten :func:`evaluate`'s result into the logged metric names (``eval/...``)."""
    metrics = {"eval/success_rate": result["success_rate"]}
    for i, name in enumerate(task_names):
        metrics[f"eval/success_rate/{name}"] = float(result["success"][i])
        metrics[f"eval/return/{name}"] = float(result["return"][i])
    metrics["eval/return"] = float(result["return"].mean())
    return metrics
