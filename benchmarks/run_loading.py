"""A recipes/train.py run directory reloaded for the diagnostic scripts.

``q_check.py``, ``rollout_trace.py`` and ``reward_probe.py`` all start from a run: its
``config.yaml`` (checked, on CPU), its eval env and, when they need the policy, the networks with
the checkpoint's weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule

from ptsl_torchrl.builders import make_agent, make_envs
from ptsl_torchrl.checkpoint import load_checkpoint
from ptsl_torchrl.config import validate_config


@dataclass
class Run:
    cfg: DictConfig
    names: list[str]  # the run's tasks, in the env's order
    env: EnvBase  # the run's eval env
    actor: TensorDictModuleBase | None = None
    loss: LossModule | None = None
    env_steps: int = 0  # env steps per task at the checkpoint


def load_run(run_dir: Path, *, agent: bool = True) -> Run:
    """The run's config and eval env; with ``agent``, its actor and loss from the checkpoint.

    The config and the checkpoint are read before the env is built.
    """
    cfg = OmegaConf.load(run_dir / "config.yaml")
    cfg.device = "cpu"
    names = validate_config(cfg)
    state = (
        load_checkpoint(run_dir / "checkpoint.pt", required=("loss", "counters")) if agent else None
    )
    _, env = make_envs(cfg, train=False)
    run = Run(cfg, names, env)
    if state is not None:
        run.actor, run.loss = make_agent(cfg, env)
        run.loss.load_state_dict(state["loss"])
        run.env_steps = int(state["counters"]["env_steps"])
    return run
