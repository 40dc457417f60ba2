from __future__ import annotations

import os

import pytest
import torch

# Keep test runs light and reproducible on small CPU machines.
torch.set_num_threads(min(2, torch.get_num_threads()))
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")


@pytest.fixture(scope="session")
def mt10_fixed_env():
    """One MT10 env for the whole session (building MT10 costs ≈10 s)."""
    from ptsl_torchrl.envs import make_metaworld_env

    env = make_metaworld_env("MT10", goals="fixed", max_episode_steps=5, seed=1)
    yield env
    env.close()
