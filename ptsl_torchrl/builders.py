"""Builders from a ``recipes/train.py`` config, shared by the train and evaluate recipes."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from ptsl_torchrl.envs import make_metaworld_env
from ptsl_torchrl.evaluation import make_eval_env
from ptsl_torchrl.models import make_actor_critic_from_env, make_qvalue_nets
from ptsl_torchrl.objectives import MultiTaskSACLoss

__all__ = ["make_agent", "make_envs", "make_worker_env_fns"]


def _train_env_kwargs(cfg: DictConfig) -> dict:
    """``make_metaworld_env``'s arguments for the training env, but its device."""
    env_cfg = cfg.env
    benchmark = env_cfg.benchmark
    return {
        # a plain list: the worker factories are pickled
        "benchmark": benchmark if isinstance(benchmark, str) else list(benchmark),
        "goals": env_cfg.goals,
        "max_episode_steps": env_cfg.max_episode_steps,
        "reward_function_version": env_cfg.reward_function_version,
        "one_hot": env_cfg.one_hot,
        "normalize_reward": env_cfg.normalize_reward,
        "vector_strategy": env_cfg.vector_strategy,
        "seed": cfg.seed,
    }


def make_envs(
    cfg: DictConfig, *, protocol: str | None = None, train: bool = True
) -> tuple[EnvBase | None, EnvBase]:
    """The training env and a separate eval env with the same seed (hence the same goals).

    ``protocol`` overrides the config's evaluation protocol. ``train=False`` builds no training
    env (``None`` in its place): with ``collector.kind=async`` the workers build their own.
    """
    env_cfg = cfg.env
    device = torch.device(cfg.device)
    train_env = make_metaworld_env(**_train_env_kwargs(cfg), device=device) if train else None
    # Evaluation reports raw returns: its env never normalises rewards.
    eval_env = make_eval_env(
        env_cfg.benchmark,
        protocol=protocol or env_cfg.protocol,
        max_episode_steps=env_cfg.max_episode_steps,
        reward_function_version=env_cfg.reward_function_version,
        one_hot=env_cfg.one_hot,
        seed=cfg.seed,
        device=device,
    )
    return train_env, eval_env


def make_worker_env_fns(
    cfg: DictConfig, task_slices: Sequence[tuple[int, int]], *, skip_goals: int = 0
) -> list[Callable[[], EnvBase]]:
    """One picklable factory per collector worker: the training env over that worker's tasks.

    Each env writes the global task ids and draws the goals of the full training env's rows
    (same seed); ``skip_goals`` starts the goal schedules that many episodes in (a resumed run).
    The envs are on the CPU, where the workers step them.
    """
    return [
        functools.partial(
            make_metaworld_env,
            **_train_env_kwargs(cfg),
            device="cpu",
            task_slice=(int(start), int(stop)),
            skip_goals=skip_goals,
        )
        for start, stop in task_slices
    ]


def make_agent(cfg: DictConfig, env: EnvBase) -> tuple[ProbabilisticActor, MultiTaskSACLoss]:
    """Actor and multi-task SAC loss (twin critics, targets, per-task α) for ``env``."""
    num_tasks = len(env.base_env.task_names)
    actor, qvalue = make_actor_critic_from_env(
        env, **OmegaConf.to_container(cfg.model, resolve=True)
    )
    device = torch.device(cfg.device)
    actor, qvalue = actor.to(device), qvalue.to(device)
    algo = cfg.algo
    loss = MultiTaskSACLoss(
        actor_network=actor,
        # two independently initialised critics (SACLoss would otherwise re-draw one uniformly)
        qvalue_network=make_qvalue_nets(qvalue),
        num_tasks=num_tasks,
        loss_function=algo.loss_function,
        alpha_init=algo.alpha_init,
        target_entropy=algo.target_entropy,
        alpha_loss_form=algo.alpha_loss_form,
    )
    loss.make_value_estimator(gamma=algo.gamma)
    return actor, loss
