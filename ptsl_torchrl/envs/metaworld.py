"""Meta-World v3 multi-task benchmarks (MT10, MT50, custom task lists) as one batched TorchRL env.

Design (why it is built this way):

* **One gymnasium vector env, wrapped once by TorchRL's ``GymWrapper``.** Stepping all T tasks
  through Meta-World's own ``SyncVectorEnv``/``AsyncVectorEnv`` and wrapping the vector env as a
  whole costs ≈7 % of raw gymnasium's throughput with sync stepping (TorchRL collector / raw
  0.93 on average, 0.88-0.97 per run, for MT10 in ``benchmarks/collect_throughput.py``), whereas a
  ``SerialEnv``/``ParallelEnv`` of T single-task TorchRL envs cost ≈40 % when this design was
  chosen. The env therefore has ``batch_size == [T]``: sub-env ``i`` runs task ``i`` in the
  benchmark's own order.
* **A lean per-step path.** With the simulator taking ≈4-7 ms per MT10 step, every 0.1 ms of
  Python around it is ≈2 % of throughput. :class:`MetaWorldEnv` therefore writes each step's
  tensordict directly instead of going through ``GymWrapper``'s generic spec-driven readers,
  the sub-envs pass on only ``info["success"]`` (the vector env merges every info entry of
  every sub-env at every step), and :class:`MetaWorldTransformedEnv` draws random actions
  straight from the action box. Outputs, specs and random draws are the same as through the
  generic paths (tested).
* **Autoreset disabled.** gymnasium's default same-step autoreset injects ``final_obs`` /
  ``final_info`` entries and replaces the last observation of an episode by the first one of the
  next. With ``AutoresetMode.DISABLED`` TorchRL drives partial resets itself, so
  ``("next", "observation")`` of the last transition is the real last observation and
  ``check_env_specs`` passes.
* **Sub-envs are built here, not by ``gym.make_vec``**, so that goals and seeding are under our
  control: Meta-World v3 ignores ``reset(seed=...)`` and draws goals from the process-global
  numpy RNG unless told otherwise. Each sub-env gets its own goal schedule (:class:`_GoalSchedule`)
  with a private ``numpy.random.Generator`` seeded from ``seed`` and the task index, so the same
  seed gives the same goals and first observations in every run and every process.
* **Time limits truncate, never terminate**, so TD targets bootstrap through them (Meta-World
  itself never terminates unless ``terminate_on_success`` is used, which we do not).
* Meta-World's observation space is built before a task is set, so its goal bounds are a stale
  ``[0, 0]`` box; we replace it by an unbounded float32 box and cast observations to float32 in
  the sub-env, which is cheaper than a ``DoubleToFloat`` transform on the batched tensordict.

Keys of every tensordict: ``observation`` (float32, 39-d, or 39+T with ``one_hot``),
``task_id`` (int64, in the observation spec so it is also under ``"next"``), ``success`` (bool,
Meta-World's per-step ``info["success"]``), ``reward``, ``done``, ``terminated``, ``truncated``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, BoundedContinuous, Categorical, Composite, Unbounded
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.envs.transforms import Transform

from ptsl_torchrl import keys
from ptsl_torchrl.envs.transforms import RunningRewardNorm

__all__ = [
    "BENCHMARKS",
    "GOAL_MODES",
    "REWARD_FUNCTION_VERSIONS",
    "VECTOR_STRATEGIES",
    "AddTaskId",
    "MetaWorldEnv",
    "MetaWorldTransformedEnv",
    "benchmark_task_names",
    "make_metaworld_env",
]

#: Benchmarks accepted by name. A list of v3 task names is accepted too.
BENCHMARKS = ("MT10", "MT50")
#: ``resample``: a new goal (among the task's 50) at every reset, the Meta-World+ protocol.
#: ``fixed``: one goal per task drawn once from the seed and kept for the whole run (PTSL paper).
#: ``cycle``: reset ``k`` uses goal ``k mod 50``; used to evaluate on every goal in turn.
GOAL_MODES = ("resample", "fixed", "cycle")
REWARD_FUNCTION_VERSIONS = ("v1", "v2")
VECTOR_STRATEGIES = ("sync", "async")
OBS_DIM = 39
ACTION_DIM = 4
#: Meta-World's own hard limit; longer episodes raise inside ``step``.
MAX_PATH_LENGTH = 500

GoalMode = Literal["resample", "fixed", "cycle"]


def _all_v3_task_names() -> list[str]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return list(ALL_V3_ENVIRONMENTS)


def benchmark_task_names(benchmark: str | Sequence[str]) -> list[str]:
    """Task names of a benchmark in Meta-World's own order (which defines the task ids).

    Args:
        benchmark: ``"MT10"``, ``"MT50"`` or a list of Meta-World v3 task names.

    Raises:
        ValueError: for an unknown benchmark or task name, or an empty / repeated task list.
    """
    if isinstance(benchmark, str):
        if benchmark not in BENCHMARKS:
            raise ValueError(
                f"unknown benchmark {benchmark!r}: expected one of {list(BENCHMARKS)} or a list of "
                "Meta-World v3 task names such as ['reach-v3', 'push-v3']"
            )
        from metaworld import env_dict

        classes = env_dict.MT10_V3 if benchmark == "MT10" else env_dict.MT50_V3
        return list(classes)
    names = list(benchmark)
    if not names:
        raise ValueError("the task list is empty: give at least one Meta-World v3 task name")
    allowed = _all_v3_task_names()
    unknown = [n for n in names if n not in allowed]
    if unknown:
        raise ValueError(f"unknown Meta-World v3 task name(s) {unknown}: allowed are {allowed}")
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be unique, got {names}")
    return names


def _make_tasks(benchmark: str | Sequence[str], names: list[str], seed: int) -> dict[str, list]:
    """The 50 goal parameterisations ("tasks") of each env class, drawn from ``seed``."""
    return _cached_tasks(benchmark if isinstance(benchmark, str) else None, tuple(names), seed)


@functools.lru_cache(maxsize=8)
def _cached_tasks(benchmark: str | None, names: tuple[str, ...], seed: int) -> dict[str, list]:
    # Drawing the goals builds every env class once (≈9 s for MT10, ≈50 s for MT50); an eval env
    # with the training seed needs the very same goals, so they are drawn once per process.
    # Tasks are immutable (pickled bytes), so sharing them between envs is safe.
    import metaworld

    if benchmark is not None:
        bench = metaworld.MT10(seed=seed) if benchmark == "MT10" else metaworld.MT50(seed=seed)
        tasks = bench.train_tasks
    else:
        tasks = [t for name in names for t in metaworld.MT1(name, seed=seed).train_tasks]
    by_name: dict[str, list] = {name: [] for name in names}
    for task in tasks:
        by_name[task.env_name].append(task)
    return by_name


class _GoalSchedule(gym.Wrapper):
    """Chooses the goal of every episode of one sub-env from a private, seeded RNG.

    ``goal_state`` (read/write through the vector env's ``get_attr``/``set_attr``) captures the
    schedule so a run can be resumed: after ``goal_state = s`` the next reset re-uses the goal that
    was current when ``s`` was taken (resets are deterministic given the goal, so the first
    observation matches too) and later resets continue the same random stream.
    """

    def __init__(self, env: gym.Env, tasks: list, mode: GoalMode, seed: int) -> None:
        super().__init__(env)
        self._tasks = tasks
        self._mode = mode
        self._rng = np.random.default_rng(seed)
        self._cursor = 0
        self._current = int(self._rng.integers(len(tasks))) if mode == "fixed" else -1
        self._replay: int | None = None
        # Meta-World's space has stale [0, 0] goal bounds (built before set_task).
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)

    def skip_goals(self, count: int) -> None:
        """Advance the schedule as if ``count`` episodes had been reset (no simulator call)."""
        for _ in range(count):
            self._next_goal()

    def _next_goal(self) -> int:
        if self._replay is not None:
            goal, self._replay = self._replay, None
        elif self._mode == "fixed":
            goal = self._current
        elif self._mode == "resample":
            goal = int(self._rng.integers(len(self._tasks)))
        else:  # cycle
            goal = self._cursor % len(self._tasks)
            self._cursor += 1
        return goal

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        goal = self._next_goal()
        if goal != self._current or not getattr(self.env.unwrapped, "_set_task_called", False):
            self.env.unwrapped.set_task(self._tasks[goal])
        self._current = goal
        obs, info = self.env.reset(seed=seed, options=options)
        return obs.astype(np.float32), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        # Only the success flag is read by the batched env. The vector env merges every info
        # entry of every sub-env into arrays at each step: Meta-World's seven entries cost
        # ≈55 µs per MT10 step, the success flag alone ≈10 µs.
        return obs.astype(np.float32), reward, terminated, truncated, {"success": info["success"]}

    @property
    def goal_index(self) -> int:
        """Index (among the task's 50) of the goal of the current episode."""
        return self._current

    @property
    def goal_state(self) -> dict[str, Any]:
        return {
            "rng": self._rng.bit_generator.state,
            "cursor": self._cursor,
            "current": self._current,
        }

    @goal_state.setter
    def goal_state(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state["rng"]
        self._cursor = int(state["cursor"])
        self._current = int(state["current"])
        self._replay = self._current if self._current >= 0 else None


def _make_subenv(
    env_cls: type,
    tasks: list,
    *,
    mode: GoalMode,
    seed: int,
    max_episode_steps: int,
    reward_function_version: str,
    skip_goals: int = 0,
) -> gym.Env:
    # Module-level (picklable) so that AsyncVectorEnv can build sub-envs in subprocesses.
    env = env_cls(reward_function_version=reward_function_version)
    env.seed(seed)
    env = gym.wrappers.TimeLimit(env, max_episode_steps)
    schedule = _GoalSchedule(env, tasks, mode, seed)
    schedule.skip_goals(skip_goals)
    return schedule


def _success_flags(info: dict[str, Any]) -> torch.Tensor:
    """Meta-World's per-step ``info["success"]`` of every sub-env (0. / 1.) as a bool tensor."""
    return torch.from_numpy(np.asarray(info["success"]) > 0.5)


class _SuccessReader(BaseInfoDictReader):
    """Reads Meta-World's per-step ``info["success"]`` of every sub-env as a bool tensor."""

    def __init__(self, num_tasks: int, device: torch.device) -> None:
        self._spec = Composite(
            {keys.SUCCESS: Categorical(2, shape=(num_tasks,), dtype=torch.bool, device=device)},
            shape=(num_tasks,),
            device=device,
        )

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        success = info_dict.get("success") if isinstance(info_dict, dict) else None
        if success is None:  # reset steps carry no success flag
            tensordict.set(keys.SUCCESS, self._spec[keys.SUCCESS].zero())
        else:
            tensordict.set(keys.SUCCESS, _success_flags(info_dict).to(tensordict.device))
        return tensordict

    def reset(self) -> None:
        pass

    @property
    def info_spec(self) -> Composite:
        return self._spec


class AddTaskId(Transform):
    """Writes the constant task index of every sub-env (and optionally its one-hot encoding).

    The id is declared in the observation spec, so that collectors copy it under ``"next"`` too:
    SAC's target is computed from ``("next", task_id)``.

    Args:
        num_tasks: T, the number of tasks of the benchmark (the range of the ids and the size of
            the one-hot encoding).
        one_hot: also append a one-hot encoding of the task id to ``observation``.
        task_id_key: key to write the id to.
        observation_key: observation key the one-hot is appended to.
        task_ids: the ids of the env's sub-envs, in order (default ``0 .. T-1``: one sub-env per
            task). An env that runs only some of the tasks (a worker's share) gives their ids,
            so that it writes the same ids and one-hot vectors as the full env does.
    """

    def __init__(
        self,
        num_tasks: int,
        *,
        one_hot: bool = False,
        task_id_key: str = keys.TASK_ID,
        observation_key: str = keys.OBSERVATION,
        task_ids: Sequence[int] | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[task_id_key])
        ids = torch.arange(num_tasks) if task_ids is None else torch.as_tensor(list(task_ids))
        if ids.numel() == 0 or ids.min() < 0 or ids.max() >= num_tasks:
            raise ValueError(f"task_ids must be non-empty ids in [0, {num_tasks}), got {task_ids}")
        self.num_tasks = num_tasks
        self.one_hot = one_hot
        self.task_id_key = task_id_key
        self.observation_key = observation_key
        self.register_buffer("_ids", ids.to(torch.int64))
        self.register_buffer("_eye", torch.eye(num_tasks, dtype=torch.float32)[ids])

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        ids = self._ids.to(td.device) if td.device is not None else self._ids
        td.set(self.task_id_key, ids)
        if self.one_hot:
            obs = td.get(self.observation_key)
            td.set(self.observation_key, torch.cat([obs, self._eye.to(obs.device)], dim=-1))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        device = observation_spec.device
        observation_spec[self.task_id_key] = Categorical(
            self.num_tasks, shape=(len(self._ids),), dtype=torch.int64, device=device
        )
        if self.one_hot:
            obs = observation_spec[self.observation_key]
            observation_spec[self.observation_key] = Unbounded(
                (*obs.shape[:-1], obs.shape[-1] + self.num_tasks), dtype=obs.dtype, device=device
            )
        return observation_spec


def _validate(
    goals: str, max_episode_steps: int, reward_function_version: str, vector_strategy: str
) -> None:
    if goals not in GOAL_MODES:
        raise ValueError(f"goals={goals!r} is not allowed: expected one of {list(GOAL_MODES)}")
    if (
        isinstance(max_episode_steps, bool)
        or not isinstance(max_episode_steps, int)
        or not 0 < max_episode_steps <= MAX_PATH_LENGTH
    ):
        raise ValueError(
            f"max_episode_steps={max_episode_steps!r} is not allowed: expected an integer in "
            f"[1, {MAX_PATH_LENGTH}] (Meta-World caps episodes at {MAX_PATH_LENGTH} steps)"
        )
    if reward_function_version not in REWARD_FUNCTION_VERSIONS:
        raise ValueError(
            f"reward_function_version={reward_function_version!r} is not allowed: expected one "
            f"of {list(REWARD_FUNCTION_VERSIONS)}"
        )
    if vector_strategy not in VECTOR_STRATEGIES:
        raise ValueError(
            f"vector_strategy={vector_strategy!r} is not allowed: expected one of "
            f"{list(VECTOR_STRATEGIES)} ('sync' steps in-process, 'async' in one subprocess "
            "per task)"
        )


class MetaWorldEnv(GymWrapper):
    """``GymWrapper`` over a Meta-World vector env, with the task names and the goal schedule.

    Built by :func:`make_metaworld_env`; not meant to be constructed directly.

    Attributes:
        vector_env: the gymnasium vector env it steps (one sub-env per task).
        task_names: the tasks of its sub-envs, in task-id order.
        task_ids: the (global) task id of every sub-env: ``0 .. T-1``, or a worker's share.
    """

    vector_env: gym.vector.VectorEnv
    task_names: list[str]
    task_ids: list[int]

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # One vector-env step written straight into a TensorDict. GymWrapper's generic path
        # (spec-driven action / observation / reward encoding, done reading, info-dict readers)
        # costs more per step than this whole method; every value below already has the dtype
        # of its spec, and the [T, 1] shape TorchRL expects for reward and done flags.
        if self.wrapper_frame_skip != 1:  # never set by make_metaworld_env
            return super()._step(tensordict)
        action = tensordict.get(keys.ACTION).detach().cpu().numpy()
        obs, reward, terminated, truncated, info = self.vector_env.step(action)
        terminated = torch.from_numpy(np.asarray(terminated, dtype=np.bool_)).unsqueeze(-1)
        truncated = torch.from_numpy(np.asarray(truncated, dtype=np.bool_)).unsqueeze(-1)
        source = {
            keys.OBSERVATION: torch.from_numpy(np.asarray(obs, dtype=np.float32)),
            keys.REWARD: torch.from_numpy(np.asarray(reward, dtype=np.float32)).unsqueeze(-1),
            keys.DONE: terminated | truncated,
            keys.TERMINATED: terminated,
            keys.TRUNCATED: truncated,
            keys.SUCCESS: _success_flags(info),
        }
        return TensorDict(source, batch_size=self.batch_size, device=self.device)

    def get_goal_state(self) -> list[dict[str, Any]]:
        """Goal-schedule state of every sub-env (for checkpoints)."""
        return list(self.vector_env.get_attr("goal_state"))

    def set_goal_state(self, state: Sequence[dict[str, Any]]) -> None:
        """Restore :meth:`get_goal_state`; takes effect at the next reset of each sub-env."""
        if len(state) != len(self.task_names):
            raise ValueError(f"expected {len(self.task_names)} sub-env states, got {len(state)}")
        self.vector_env.set_attr("goal_state", list(state))

    def goal_indices(self) -> list[int]:
        """Index (among each task's 50 goals) of the current goal of every sub-env."""
        return [int(g) for g in self.vector_env.get_attr("goal_index")]


class MetaWorldTransformedEnv(TransformedEnv):
    """The ``TransformedEnv`` :func:`make_metaworld_env` returns: its transforms over a
    :class:`MetaWorldEnv`, with a direct uniform sampler for random actions.

    TorchRL's ``rand_action`` samples through the generic spec machinery (composite spec, then
    bounded spec, then a new TensorDict merged into the input): ≈50 µs per MT10 step, which a
    collector pays at every step of its random warm-up. When the action spec is a single float
    box (ours: ``[-1, 1]^4`` per task, unless a transform changes it) the same draws are made
    here directly: one ``uniform_`` over the batch, mapped onto ``[low, high]`` as
    ``Bounded.rand`` does, so a given torch seed gives the same actions either way.
    """

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        spec = self.full_action_spec
        cached = self.__dict__.get("_uniform_action")
        if cached is None or cached[0] is not spec:
            # Specs are cached objects (appending a transform builds new ones), so the action
            # spec is inspected once per spec object, not once per step. Its bounds are read
            # once too: each read of ``space.low`` / ``space.high`` makes a copy.
            leaf = spec.get(keys.ACTION, None) if list(spec.keys()) == [keys.ACTION] else None
            box = None
            if (
                type(leaf) in (Bounded, BoundedContinuous)
                and leaf.dtype.is_floating_point
                and self.batch_locked
            ):
                low, high = leaf.space.low, leaf.space.high
                box = (leaf.shape, leaf.dtype, leaf.device, low, high, high - low)
            cached = (spec, box)
            self.__dict__["_uniform_action"] = cached
        box = cached[1]
        if box is None:
            return super().rand_action(tensordict)
        shape, dtype, device, low, high, width = box
        action = torch.empty(shape, dtype=dtype, device=device).uniform_() * width + low
        # Rounding can land a hair outside the box; clamp it back as Bounded.rand does.
        action = action.clamp_(low, high)
        if tensordict is None:
            return TensorDict({keys.ACTION: action}, batch_size=self.batch_size, device=self.device)
        tensordict.set(keys.ACTION, action)
        return tensordict


def make_metaworld_env(
    benchmark: str | Sequence[str] = "MT10",
    *,
    goals: GoalMode = "resample",
    max_episode_steps: int = MAX_PATH_LENGTH,
    reward_function_version: Literal["v1", "v2"] = "v2",
    one_hot: bool = False,
    normalize_reward: bool = False,
    vector_strategy: Literal["sync", "async"] = "sync",
    seed: int = 0,
    device: str | torch.device = "cpu",
    task_slice: tuple[int, int] | None = None,
    skip_goals: int = 0,
) -> MetaWorldTransformedEnv:
    """Build a Meta-World v3 multi-task benchmark as one batched TorchRL env.

    Args:
        benchmark: ``"MT10"``, ``"MT50"`` or a list of Meta-World v3 task names. Sub-env ``i``
            runs task ``i`` in the benchmark's order; its ``task_id`` is ``i``.

    Keyword Args:
        goals: ``"resample"`` (default, Meta-World+ protocol: a new goal among the task's 50 at
            every reset), ``"fixed"`` (one goal per task drawn once from ``seed``, kept for the
            whole run: the PTSL paper's protocol) or ``"cycle"`` (goal ``k mod 50`` at reset
            ``k``: evaluation on every goal).
        max_episode_steps: episode length; episodes end by truncation. 500 (default) is
            Meta-World v3's; the PTSL paper used 150.
        reward_function_version: ``"v2"`` (default, rewards in [0, 10]) or ``"v1"``
            (paper-like protocol).
        one_hot: append a one-hot task id to the observation (39 + T dims).
        normalize_reward: divide each task's reward by a running estimate of its standard
            deviation, as the PTSL paper's code does (:class:`RunningRewardNorm`).
        vector_strategy: ``"sync"`` (default) steps all tasks in-process; ``"async"`` runs one
            subprocess per task (scripts using it need an ``if __name__ == "__main__":`` guard,
            since TorchRL switches multiprocessing to spawn).
        seed: the same seed gives the same goals and first observations in every run.
        device: device of the tensordicts.
        task_slice: ``(start, stop)``: run only the benchmark's tasks ``start .. stop - 1`` (a
            collector worker's share). Sub-env ``k`` then runs task ``start + k`` and writes
            its global ``task_id`` (and one-hot over all T tasks); its goals and first
            observations are those of row ``start + k`` of the full env (same seed). ``None``
            (default): every task.
        skip_goals: start every goal schedule as if this many episodes had already been reset
            (a collector worker that continues a run: ``env_steps // max_episode_steps``).

    Returns:
        A ``TransformedEnv`` (:class:`MetaWorldTransformedEnv`) with ``batch_size == [T]``. Its
        base env (``env.base_env``) has ``task_names`` and ``get_goal_state`` /
        ``set_goal_state`` for checkpoints.

    Raises:
        ValueError: on an unknown benchmark / task name, a ``goals`` value not in
            :data:`GOAL_MODES`, a non-positive (or > 500) episode length, an unknown reward
            version or vector strategy; raised before any simulator starts.

    Examples:
        >>> env = make_metaworld_env("MT10", goals="fixed", max_episode_steps=150, seed=1)
        >>> env.batch_size
        torch.Size([10])
        >>> td = env.rollout(3)
        >>> td["next", "task_id"][:, 0]
        tensor([0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    """
    all_names = benchmark_task_names(benchmark)
    _validate(goals, max_episode_steps, reward_function_version, vector_strategy)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed={seed!r} is not allowed: expected a non-negative integer")
    if isinstance(skip_goals, bool) or not isinstance(skip_goals, int) or skip_goals < 0:
        raise ValueError(f"skip_goals={skip_goals!r} is not allowed: expected an integer >= 0")
    start, stop = (0, len(all_names)) if task_slice is None else (int(i) for i in task_slice)
    if not 0 <= start < stop <= len(all_names):
        raise ValueError(
            f"task_slice={task_slice!r} is not allowed: expected (start, stop) with "
            f"0 <= start < stop <= {len(all_names)}"
        )
    names = all_names[start:stop]

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    # MT10 / MT50 draw the goals of all their tasks together: a share of them needs the whole
    # draw. A task list draws each task's goals on its own: only the share's are drawn.
    tasks = _make_tasks(benchmark, all_names if isinstance(benchmark, str) else names, seed)
    env_fns = [
        functools.partial(
            _make_subenv,
            ALL_V3_ENVIRONMENTS[name],
            tasks[name],
            mode=goals,
            # One independent stream per (seed, task): a task's goals do not depend on which
            # other tasks share the benchmark.
            seed=int(np.random.SeedSequence([seed, i]).generate_state(1)[0]),
            max_episode_steps=max_episode_steps,
            reward_function_version=reward_function_version,
            skip_goals=skip_goals,
        )
        for i, name in enumerate(names, start=start)
    ]
    vector_cls = {"sync": gym.vector.SyncVectorEnv, "async": gym.vector.AsyncVectorEnv}
    venv = vector_cls[vector_strategy](env_fns, autoreset_mode=gym.vector.AutoresetMode.DISABLED)

    device = torch.device(device)
    base = MetaWorldEnv(venv, device=device)
    base.vector_env = venv
    base.task_names = names
    base.task_ids = list(range(start, stop))
    base.set_info_dict_reader(_SuccessReader(len(names), device))
    task_id = AddTaskId(len(all_names), one_hot=one_hot, task_ids=base.task_ids)
    env = MetaWorldTransformedEnv(base, task_id)
    if normalize_reward:
        env.append_transform(RunningRewardNorm(len(names)))
    return env


def action_spec_unbatched(env: TransformedEnv) -> Bounded:
    """The per-task action spec (shape ``(4,)``), as SAC's target entropy and actors expect."""
    spec = env.full_action_spec_unbatched[keys.ACTION]
    return spec
