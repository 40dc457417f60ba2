"""Builders from a ``recipes/train.py`` config, shared by the train and evaluate recipes."""

from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from ptsl_torchrl.envs import make_metaworld_env
from ptsl_torchrl.evaluation import make_eval_env
from ptsl_torchrl.models import make_actor_critic_from_env, make_qvalue_nets
from ptsl_torchrl.objectives import MultiTaskSACLoss

__all__ = ["make_agent", "make_envs"]


def make_envs(cfg: DictConfig, *, protocol: str | None = None) -> tuple[EnvBase, EnvBase]:
    """The training env and a separate eval env with the same seed (hence the same goals).

    ``protocol`` overrides the config's evaluation protocol.
    """
    env_cfg = cfg.env
    kwargs = {
        "max_episode_steps": env_cfg.max_episode_steps,
        "reward_function_version": env_cfg.reward_function_version,
        "one_hot": env_cfg.one_hot,
        "seed": cfg.seed,
        "device": torch.device(cfg.device),
    }
    train_env = make_metaworld_env(
        env_cfg.benchmark,
        goals=env_cfg.goals,
        vector_strategy=env_cfg.vector_strategy,
        normalize_reward=env_cfg.normalize_reward,
        **kwargs,
    )
    # Evaluation reports raw returns: its env never normalises rewards.
    eval_env = make_eval_env(env_cfg.benchmark, protocol=protocol or env_cfg.protocol, **kwargs)
    return train_env, eval_env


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
