"""make_actor_critic_from_env: the builder that reads tasks, observation and action from the env."""

from __future__ import annotations

import pytest
import torch

from ptsl_torchrl import keys
from ptsl_torchrl.envs import action_spec_unbatched
from ptsl_torchrl.models import make_actor_critic, make_actor_critic_from_env, make_qvalue_nets
from ptsl_torchrl.objectives import MultiTaskSACLoss

SMALL = {"hidden_dim": 16, "num_layers": 2}


@pytest.mark.parametrize("arch", ["mtsac", "care"])
def test_reads_what_the_env_knows(mt10_fixed_env, arch):
    env = mt10_fixed_env
    torch.manual_seed(0)
    actor, qvalue = make_actor_critic_from_env(env, arch=arch, **SMALL)
    torch.manual_seed(0)
    want_actor, want_qvalue = make_actor_critic(
        arch=arch,
        num_tasks=len(env.base_env.task_names),
        observation_dim=env.observation_spec[keys.OBSERVATION].shape[-1],
        action_spec=action_spec_unbatched(env),
        task_names=env.base_env.task_names,
        **SMALL,
    )
    assert actor.spec[keys.ACTION] == want_actor.spec[keys.ACTION]
    assert actor.spec[keys.ACTION].shape == (4,)
    for got, want in ((actor, want_actor), (qvalue, want_qvalue)):
        assert got.in_keys == want.in_keys
        got_state, want_state = got.state_dict(), want.state_dict()
        assert got_state.keys() == want_state.keys()
        for name, value in want_state.items():
            assert torch.equal(got_state[name], value), name
    # The actor acts in the env, and the loss sets -|A| per task from the actor's spec.
    td = actor(env.reset())
    assert td[keys.ACTION].shape == (10, 4)
    loss = MultiTaskSACLoss(actor, make_qvalue_nets(qvalue), num_tasks=10)
    torch.testing.assert_close(loss.target_entropy, torch.full((10,), -4.0))


@pytest.mark.parametrize("name", ["num_tasks", "observation_dim", "action_spec", "task_names"])
def test_refuses_what_it_reads(mt10_fixed_env, name):
    with pytest.raises(ValueError, match=f"reads {name} from the env"):
        make_actor_critic_from_env(mt10_fixed_env, arch="mtsac", **{name: None}, **SMALL)
