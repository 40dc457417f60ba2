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


@pytest.fixture
def fused_ptsl_task_at(monkeypatch):
    """The ``task_at`` of every call of the fused PTSL stack, in order (None: not folded)."""
    from ptsl_torchrl.modules import ptsl_fused

    calls = []
    forward = ptsl_fused._run

    def spy(*args):
        calls.append(args[4] if len(args) > 4 else None)
        return forward(*args)

    monkeypatch.setattr(ptsl_fused, "_run", spy)
    return calls


@pytest.fixture
def compiled_bodies():
    """The fused stacks' compiled bodies, or a skip where they cannot be built here.

    With ``PTSL_TORCHRL_REQUIRE_NATIVE=1`` (CI) a failed build fails the test instead.
    """
    from ptsl_torchrl.modules import native

    ext = native.extension()
    if ext is None:
        if os.environ.get("PTSL_TORCHRL_REQUIRE_NATIVE") == "1":
            pytest.fail("the C++ extension did not build (see the logged warning)")
        pytest.skip("the C++ extension is switched off or cannot be built here")
    return ext
