"""Which evaluation protocol a run followed, read from the settings it actually used.

Meta-World numbers are comparable only within one protocol, so every reported number carries a
protocol label. The label is derived from the run's env settings and evaluation episodes, never
from the ``env.protocol`` switch alone (which only picks the eval goals): a run of
``env=mt10_paper`` with v2 rewards is not a paper-protocol run, and is labelled as custom with
its settings spelled out.

Named protocols (:data:`NAMED_PROTOCOLS`):

* ``paper``: the PTSL paper's code: one fixed goal per task, 150-step episodes, v1 rewards
  normalised by a running std, one deterministic eval episode per task on the training goals;
* ``mwplus``: Meta-World+: a new goal at every reset, 500-step episodes, raw v2 rewards, one
  eval episode on each of every task's 50 goals.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

__all__ = [
    "CUSTOM_PREFIX",
    "GOALS_PER_TASK",
    "NAMED_PROTOCOLS",
    "PROTOCOL_LABELS",
    "ProtocolSettings",
    "is_protocol",
    "protocol_label",
    "protocol_of",
]


class ProtocolSettings(NamedTuple):
    """What decides whether two runs' numbers are comparable.

    Attributes:
        goals: training goals, ``"fixed"`` / ``"resample"`` / ``"cycle"``.
        max_episode_steps: episode length.
        reward_function_version: ``"v1"`` or ``"v2"``.
        normalize_reward: training rewards divided by a running std.
        eval_goals: ``"training"`` (the paper's eval on the training goals) or ``"all"`` (each
            of the task's 50 goals in turn, Meta-World+).
        eval_episodes: eval episodes per task.
    """

    goals: str
    max_episode_steps: int
    reward_function_version: str
    normalize_reward: bool
    eval_goals: str
    eval_episodes: int

    def describe(self) -> str:
        """The settings in words, e.g. ``fixed goals, 150 steps, v2 reward, ...``."""
        reward = f"{self.reward_function_version} reward" + (
            ", normalised" if self.normalize_reward else ""
        )
        if self.eval_goals == "training":
            where = "the training goals"
        elif self.eval_episodes < GOALS_PER_TASK:  # every evaluation starts again from goal 0
            where = f"the first {self.eval_episodes} of the {GOALS_PER_TASK} goals"
        else:  # episode k runs goal k mod 50
            where = f"all {GOALS_PER_TASK} goals in turn"
        return (
            f"{self.goals} goals, {self.max_episode_steps} steps, {reward}, "
            f"{self.eval_episodes} eval episode{'s' if self.eval_episodes != 1 else ''} "
            f"per task on {where}"
        )


#: Meta-World pre-samples this many goals per task; the Meta-World+ eval cycles through them.
GOALS_PER_TASK = 50
#: The protocols reported by name.
NAMED_PROTOCOLS: dict[str, ProtocolSettings] = {
    "paper": ProtocolSettings("fixed", 150, "v1", True, "training", 1),
    "mwplus": ProtocolSettings("resample", 500, "v2", False, "all", GOALS_PER_TASK),
}
#: Labels of the named protocols, printed next to every number.
PROTOCOL_LABELS: dict[str, str] = {
    "paper": "paper protocol (fixed goals, 150 steps, v1 reward)",
    "mwplus": "Meta-World+ protocol (resampled goals, 500 steps, v2 reward)",
}
#: A run that matches no named protocol has the protocol ``f"{CUSTOM_PREFIX}<settings>"``.
CUSTOM_PREFIX = "custom: "
#: Eval episodes per task of each eval-goal mode when the config leaves it unset (null).
_DEFAULT_EPISODES = {"paper": 1, "mwplus": GOALS_PER_TASK}


def protocol_of(env: Mapping[str, Any], eval_episodes: int | None) -> str:
    """The protocol of a run with these env settings: ``"paper"``, ``"mwplus"`` or custom.

    Args:
        env: the run's ``env`` config section (``goals``, ``max_episode_steps``,
            ``reward_function_version``, ``normalize_reward`` and ``protocol``, which picks the
            eval goals).
        eval_episodes: the run's eval episodes per task; ``None``: the eval protocol's default.

    Returns:
        A named protocol's key, or ``"custom: <settings in words>"``.

    Raises:
        ValueError: ``env.protocol`` is not ``"paper"`` or ``"mwplus"``, or a setting is
            missing.
    """
    missing = [
        k
        for k in ("goals", "max_episode_steps", "reward_function_version", "normalize_reward")
        if k not in env
    ]
    if missing or "protocol" not in env:
        raise ValueError(f"env settings lack {missing or ['protocol']}")
    eval_mode = env["protocol"]
    if eval_mode not in _DEFAULT_EPISODES:
        raise ValueError(f"env.protocol={eval_mode!r}: expected one of {list(_DEFAULT_EPISODES)}")
    settings = ProtocolSettings(
        goals=str(env["goals"]),
        max_episode_steps=int(env["max_episode_steps"]),
        reward_function_version=str(env["reward_function_version"]),
        normalize_reward=bool(env["normalize_reward"]),
        eval_goals="training" if eval_mode == "paper" else "all",
        eval_episodes=int(eval_episodes or _DEFAULT_EPISODES[eval_mode]),
    )
    for name, named in NAMED_PROTOCOLS.items():
        if settings == named:
            return name
    return CUSTOM_PREFIX + settings.describe()


def is_protocol(protocol: object) -> bool:
    """Whether ``protocol`` is a value :func:`protocol_of` can return."""
    return isinstance(protocol, str) and (
        protocol in NAMED_PROTOCOLS
        or (protocol.startswith(CUSTOM_PREFIX) and len(protocol) > len(CUSTOM_PREFIX))
    )


def protocol_label(protocol: str) -> str:
    """The label printed next to a number of this protocol."""
    if protocol in PROTOCOL_LABELS:
        return PROTOCOL_LABELS[protocol]
    if is_protocol(protocol):
        return f"custom protocol ({protocol[len(CUSTOM_PREFIX) :]})"
    raise ValueError(f"unknown protocol {protocol!r}")
