"""The state of a training run's parts that are not ``nn.Module``s, for checkpoints.

Each class wraps one part with ``state_dict`` / ``load_state_dict``, so that the training recipe
keeps a single mapping of everything it checkpoints and restores.

* :class:`BufferState`: only the filled part of a replay buffer's storage (a cloned copy, so the
  checkpoint grows with what is stored, not with the buffer's capacity), plus its writer's and
  sampler's state.
* :class:`EnvState`: the goal schedule of the multi-task env and its transforms' state.
* :class:`WorkerEnvState`: its stand-in with ``collector.kind=async``, where the envs live in the
  collector's workers and a resumed run restarts them (nothing to save).
* :class:`CollectorState`: TorchRL's collector state (frame counter, trajectory ids) without the
  policy weights (the loss holds them) and without the env (:class:`EnvState` holds it).
"""

from __future__ import annotations

from typing import Any

from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer
from torchrl.envs import TransformedEnv

__all__ = ["BufferState", "CollectorState", "EnvState", "WorkerEnvState"]


class BufferState:
    """Compact state of a 2-D ``[time, task]`` replay buffer (see ``make_replay_buffer``)."""

    def __init__(self, buffer: ReplayBuffer) -> None:
        self.buffer = buffer

    def state_dict(self) -> dict[str, Any]:
        storage = self.buffer.storage
        filled = len(storage) > 0
        # ``storage[:]`` is the filled rows (a view): clone it, or torch.save writes the whole
        # preallocated tensor behind the view.
        data = storage[:].clone().to_dict() if filled else {}
        return {
            "data": data,
            "rows": int(storage.shape[0]) if filled else 0,
            "writer": self.buffer.writer.state_dict(),
            "sampler": self.buffer.sampler.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(self.buffer.storage) > 0:
            raise RuntimeError("the replay buffer must be empty before its state is restored")
        rows = int(state["rows"])
        if rows:
            data = TensorDict(state["data"]).auto_batch_size_(batch_dims=2)
            if data.shape[0] != rows:
                raise ValueError(f"buffer state holds {data.shape[0]} rows, expected {rows}")
            # Collector batches are [task, time]: extend with the same layout.
            self.buffer.extend(data.transpose(0, 1))
        self.buffer.writer.load_state_dict(state["writer"])
        self.buffer.sampler.load_state_dict(state["sampler"])


class EnvState:
    """Goal schedule and transform state of the batched multi-task env."""

    def __init__(self, env: TransformedEnv) -> None:
        self.env = env

    def state_dict(self) -> dict[str, Any]:
        return {
            "goals": self.env.base_env.get_goal_state(),
            "transforms": self.env.transform.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env.base_env.set_goal_state(state["goals"])
        self.env.transform.load_state_dict(state["transforms"])


class WorkerEnvState:
    """The env part of an async-collection run's state: the envs live in the workers.

    A resumed run restarts every worker's env at a fresh episode, its goal schedules advanced by
    the episodes already run (``skip_goals``); with ``normalize_reward`` the running reward
    statistics restart too.
    """

    def state_dict(self) -> dict[str, Any]:
        return {"in_workers": True}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass  # a serial run's env state too: the workers build fresh envs


class CollectorState:
    """A collector's counters and trajectory ids."""

    _SKIP = ("policy_state_dict", "env_state_dict")

    def __init__(self, collector: Collector) -> None:
        self.collector = collector

    def state_dict(self) -> dict[str, Any]:
        state = self.collector.state_dict()
        return {k: v for k, v in state.items() if k not in self._SKIP}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.collector.load_state_dict(dict(state), strict=False)
