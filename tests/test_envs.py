from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import ActionDiscretizer, GymWrapper
from torchrl.envs.utils import check_env_specs

from ptsl_torchrl import keys
from ptsl_torchrl.envs import benchmark_task_names, make_metaworld_env

SMALL = ["reach-v3", "drawer-close-v3", "button-press-topdown-v3"]


def test_check_env_specs_mt10(mt10_fixed_env):
    check_env_specs(mt10_fixed_env)
    assert mt10_fixed_env.batch_size == torch.Size([10])
    obs_spec = mt10_fixed_env.observation_spec
    assert obs_spec[keys.OBSERVATION].shape == (10, 39)
    assert obs_spec[keys.OBSERVATION].dtype == torch.float32
    assert obs_spec[keys.TASK_ID].dtype == torch.int64


def test_task_ids_follow_benchmark_order(mt10_fixed_env):
    names = benchmark_task_names("MT10")
    assert names[:3] == ["reach-v3", "push-v3", "pick-place-v3"]
    assert mt10_fixed_env.base_env.task_names == names
    td = mt10_fixed_env.rollout(2)
    expected = torch.arange(10).unsqueeze(-1).expand(10, 2)
    assert torch.equal(td[keys.TASK_ID], expected)
    assert torch.equal(td[keys.NEXT, keys.TASK_ID], expected)


def test_success_present_and_binary(mt10_fixed_env):
    td = mt10_fixed_env.rollout(3)
    success = td[keys.NEXT, keys.SUCCESS]
    assert success.dtype == torch.bool
    assert success.shape == (10, 3)


def test_truncation_at_max_steps_keeps_final_observation(mt10_fixed_env):
    steps = 5
    td = mt10_fixed_env.rollout(2 * steps, break_when_any_done=False)
    truncated = td[keys.NEXT, keys.TRUNCATED].squeeze(-1)
    expected = torch.zeros(10, 2 * steps, dtype=torch.bool)
    expected[:, steps - 1] = True
    expected[:, 2 * steps - 1] = True
    assert torch.equal(truncated, expected)
    assert not td[keys.NEXT, keys.TERMINATED].any()
    # The last transition's next observation is the real last state, not the next reset state.
    last_next = td[keys.NEXT, keys.OBSERVATION][:, steps - 1]
    first_of_next_episode = td[keys.OBSERVATION][:, steps]
    assert not torch.allclose(last_next, first_of_next_episode)
    # With fixed goals, resets are deterministic: the second episode starts where the first did.
    torch.testing.assert_close(first_of_next_episode, td[keys.OBSERVATION][:, 0])


def test_direct_step_matches_the_gym_wrapper_step():
    # MetaWorldEnv writes its step tensordict itself; it must hold exactly what GymWrapper's
    # generic step path makes of the same vector-env steps (resets included: 3-step episodes).
    direct = make_metaworld_env(SMALL, goals="resample", max_episode_steps=3, seed=7)
    generic = make_metaworld_env(SMALL, goals="resample", max_episode_steps=3, seed=7)
    generic.base_env._step = functools.partial(GymWrapper._step, generic.base_env)
    torch.manual_seed(0)
    a = direct.rollout(8, break_when_any_done=False)
    torch.manual_seed(0)
    b = generic.rollout(8, break_when_any_done=False)
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key


def test_random_actions_match_torchrl_spec_sampling(mt10_fixed_env):
    torch.manual_seed(3)
    ours = mt10_fixed_env.rand_action()[keys.ACTION]
    torch.manual_seed(3)
    generic = mt10_fixed_env.full_action_spec.rand()[keys.ACTION]
    assert torch.equal(ours, generic)
    td = mt10_fixed_env.reset()
    assert mt10_fixed_env.rand_action(td) is td
    assert td[keys.ACTION].shape == (10, 4)
    assert mt10_fixed_env.action_spec.is_in(td[keys.ACTION])


def test_random_actions_follow_a_transformed_action_spec():
    env = make_metaworld_env(SMALL, max_episode_steps=3, seed=0)
    env.rand_action()  # caches the float box of the untransformed spec
    env.append_transform(ActionDiscretizer(3))
    action = env.rand_action()[keys.ACTION]
    assert action.dtype == torch.int64
    assert env.action_spec.is_in(action)


def _goals_over_episodes(env, episodes: int, steps: int) -> torch.Tensor:
    td = env.rollout(episodes * steps, break_when_any_done=False)
    # goal xyz is the last 3 entries of the observation; one row per episode start
    return td[keys.OBSERVATION][:, ::steps, -3:]


def test_fixed_goals_stay_and_resample_changes():
    fixed = make_metaworld_env(SMALL, goals="fixed", max_episode_steps=3, seed=2)
    resample = make_metaworld_env(SMALL, goals="resample", max_episode_steps=3, seed=2)
    g_fixed = _goals_over_episodes(fixed, 4, 3)
    assert torch.equal(g_fixed, g_fixed[:, :1].expand_as(g_fixed))
    g_res = _goals_over_episodes(resample, 4, 3)
    for task in range(len(SMALL)):
        assert not torch.equal(g_res[task], g_res[task, :1].expand_as(g_res[task])), SMALL[task]


def test_cycle_visits_goals_in_order():
    env = make_metaworld_env(["reach-v3"], goals="cycle", max_episode_steps=2, seed=0)
    seen = []
    for _ in range(3):
        env.reset()
        seen.append(env.base_env.goal_indices()[0])
    assert seen == [0, 1, 2]


def test_same_seed_same_observations():
    def run(seed):
        env = make_metaworld_env(SMALL, goals="resample", max_episode_steps=4, seed=seed)
        torch.manual_seed(0)
        return env.rollout(10, break_when_any_done=False)[keys.NEXT, keys.OBSERVATION]

    a, b, c = run(5), run(5), run(6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_one_hot_appends_task_id():
    env = make_metaworld_env(SMALL, one_hot=True, max_episode_steps=3, seed=0)
    check_env_specs(env)
    obs = env.reset()[keys.OBSERVATION]
    assert obs.shape == (3, 39 + 3)
    assert torch.equal(obs[:, 39:], torch.eye(3))


def test_goal_state_round_trip_reproduces_the_run():
    # A checkpoint is taken right after a reset (as the collector leaves the env at an episode
    # boundary); a fresh env given that state must continue exactly like the original.
    env = make_metaworld_env(SMALL, goals="resample", max_episode_steps=2, seed=4)
    env.rollout(4, break_when_any_done=False)
    td_reset = env.reset()
    state = env.base_env.get_goal_state()
    torch.manual_seed(1)
    after = env.rollout(6, auto_reset=False, tensordict=td_reset, break_when_any_done=False)

    fresh = make_metaworld_env(SMALL, goals="resample", max_episode_steps=2, seed=4)
    fresh.base_env.set_goal_state(state)
    torch.manual_seed(1)
    resumed = fresh.rollout(6, break_when_any_done=False)
    torch.testing.assert_close(after[keys.OBSERVATION], resumed[keys.OBSERVATION])
    torch.testing.assert_close(
        after[keys.NEXT, keys.OBSERVATION], resumed[keys.NEXT, keys.OBSERVATION]
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"benchmark": "MT7"}, "MT10"),
        ({"benchmark": ["reach-v3", "not-a-task-v3"]}, "not-a-task-v3"),
        ({"benchmark": []}, "empty"),
        ({"goals": "random"}, "resample"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"max_episode_steps": -5}, "max_episode_steps"),
        ({"max_episode_steps": 501}, "500"),
        ({"reward_function_version": "v3"}, "v2"),
        ({"vector_strategy": "threads"}, "async"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_input_raises_before_building(kwargs, match, monkeypatch):
    import metaworld

    def boom(*args, **kw):
        raise AssertionError("a simulator was built before validation")

    monkeypatch.setattr(metaworld, "MT10", boom)
    monkeypatch.setattr(metaworld, "MT1", boom)
    kwargs = {"benchmark": "MT10", **kwargs}
    with pytest.raises(ValueError, match=match):
        make_metaworld_env(kwargs.pop("benchmark"), **kwargs)


@pytest.mark.slow
def test_check_env_specs_mt50():
    env = make_metaworld_env("MT50", goals="fixed", max_episode_steps=5, seed=1)
    check_env_specs(env)
    assert env.batch_size == torch.Size([50])
    assert env.base_env.task_names == benchmark_task_names("MT50")
    td = env.rollout(2)
    assert torch.equal(td[keys.TASK_ID][:, 0], torch.arange(50))
    env.close()


def test_running_reward_norm_matches_the_reference_formula():
    from ptsl_torchrl.envs import RunningRewardNorm

    norm = RunningRewardNorm(2)
    rewards = torch.tensor([[[100.0], [1.0]], [[300.0], [2.0]], [[50.0], [0.5]]])
    mean, var = torch.zeros(2, 1), torch.ones(2, 1)
    for r in rewards:
        mean = 0.999 * mean + 0.001 * r
        var = 0.999 * var + 0.001 * (r - mean) ** 2
        torch.testing.assert_close(norm._apply_transform(r), r / (var.sqrt() + 1e-8))
    assert set(norm.state_dict()) == {"mean", "var"}


def test_normalize_reward_option():
    env = make_metaworld_env(SMALL, normalize_reward=True, max_episode_steps=3, seed=0)
    check_env_specs(env)
    assert env.transform[-1].__class__.__name__ == "RunningRewardNorm"
