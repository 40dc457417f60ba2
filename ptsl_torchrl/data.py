"""Replay buffers and collectors over the batched multi-task env.

Storage layout: a TorchRL storage with ``ndim=2``, indexed ``[time, task]``. The collector's
batches come as ``[T, frames]`` (env batch first) and TorchRL's 2-D storages write them time-major,
so extending costs one copy and a task-balanced, task-major batch is a single fancy index
(≈1 ms for 1,280 samples out of 1 M; a flat 1-D storage plus a per-task filter costs tens of ms).

Samplers:

* ``"uniform"``: TorchRL's :class:`~torchrl.data.replay_buffers.RandomSampler`, uniform over all
  stored transitions (the reference code's sampling).
* ``"task_balanced"``: :class:`TaskBalancedSampler`, ``batch_size / T`` transitions of every task,
  grouped task-major (all of task 0, then all of task 1, ...). PTSL's per-task layers rely on this
  grouping to run one batched matmul over the T task weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ReplayBuffer,
)
from torchrl.data.replay_buffers import RandomSampler, Sampler, Storage
from torchrl.envs import EnvBase

__all__ = [
    "SAMPLERS",
    "STORAGES",
    "MultiTaskReplayBuffer",
    "TaskBalancedSampler",
    "make_collector",
    "make_replay_buffer",
]

SAMPLERS = ("task_balanced", "uniform")
STORAGES = ("tensor", "memmap")


class TaskBalancedSampler(Sampler):
    """Samples ``batch_size / T`` transitions of every task, in task-major order.

    Works on a 2-D ``[time, task]`` storage (see :func:`make_replay_buffer`). Time indices are
    drawn uniformly, with replacement, among the filled rows, independently for each task.

    Args:
        num_tasks: T, the size of the storage's task dimension.

    Examples:
        >>> rb = make_replay_buffer(num_tasks=10, capacity=1000, batch_size=20)
        >>> # after rb.extend(collector_batch), rb.sample()["task_id"] is
        >>> # [0, 0, 1, 1, ..., 9, 9]
    """

    requires_shared_state = False

    def __init__(self, num_tasks: int) -> None:
        super().__init__()
        if num_tasks < 1:
            raise ValueError(f"num_tasks must be >= 1, got {num_tasks}")
        self.num_tasks = num_tasks

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        if batch_size % self.num_tasks:
            raise ValueError(
                f"a task-balanced batch needs batch_size divisible by the number of tasks "
                f"({self.num_tasks}), got {batch_size}"
            )
        if storage.ndim != 2 or storage.shape[1] != self.num_tasks:
            raise ValueError(
                f"TaskBalancedSampler needs a [time, task] storage with {self.num_tasks} tasks; "
                f"got a storage of shape {tuple(storage.shape)}"
            )
        filled = storage.shape[0]  # filled rows of the [time, task] storage
        if filled == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        per_task = batch_size // self.num_tasks
        # (T * per_task,): task-major ids, then one uniform time index per sample.
        task_idx = torch.arange(self.num_tasks).repeat_interleave(per_task)
        time_idx = torch.randint(filled, (batch_size,))
        return (time_idx, task_idx), {}

    def _empty(self) -> None:
        pass

    def dumps(self, path: Any) -> None:
        pass  # stateless: randomness comes from torch's global RNG

    def loads(self, path: Any) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass


class MultiTaskReplayBuffer(ReplayBuffer):
    """A TorchRL :class:`~torchrl.data.ReplayBuffer` over a 2-D ``[time, task]`` storage.

    The same buffer, with one check at the door: :meth:`extend` takes batches of batch size
    ``[T, steps]`` (tasks first, as the collector yields them) and :meth:`add` one step of every
    task (``[T]``). A batch flattened with ``reshape(-1)`` has lost which row is which task, so
    it is refused with a one-line message instead of TorchRL's internal transpose error (or, for
    a wrong task count, a silently mis-shaped storage). Build it with :func:`make_replay_buffer`.

    Args:
        num_tasks: T, the size of the storage's task dimension.
        **kwargs: :class:`~torchrl.data.ReplayBuffer`'s keyword arguments.
    """

    def __init__(self, *, num_tasks: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.num_tasks = num_tasks

    def _check_batch(self, data: Any, expected: tuple, method: str) -> None:
        batch_size = getattr(data, "batch_size", None)
        if not isinstance(data, TensorDictBase) or batch_size is None:
            return
        ndim, num_tasks = len(expected), self.num_tasks
        if len(batch_size) == ndim and batch_size[0] == num_tasks:
            return
        raise ValueError(
            f"{method}() of this [time, task] replay buffer takes a batch of batch size "
            f"[{', '.join(expected)}] with T={num_tasks} (batch dim 0 = tasks, as the collector "
            f"yields it), got {list(batch_size)}; do not flatten the collector's batch "
            "(reshape(-1))."
        )

    def extend(self, data: Sequence, **kwargs: Any) -> torch.Tensor:
        """Writes a ``[T, steps]`` batch (see :class:`~torchrl.data.ReplayBuffer`).

        Raises:
            ValueError: the batch is not ``[T, steps]`` (e.g. flattened to ``[T * steps]``).
        """
        self._check_batch(data, ("T", "steps"), "extend")
        return super().extend(data, **kwargs)

    def add(self, data: Any) -> int:
        """Writes one step of every task, a ``[T]`` batch.

        Raises:
            ValueError: the batch is not ``[T]``.
        """
        self._check_batch(data, ("T",), "add")
        return super().add(data)


def make_replay_buffer(
    *,
    num_tasks: int,
    capacity: int = 1_000_000,
    batch_size: int = 1280,
    sampler: Literal["task_balanced", "uniform"] = "task_balanced",
    storage: Literal["tensor", "memmap"] = "tensor",
    scratch_dir: str | None = None,
    device: str | torch.device = "cpu",
    prefetch: int | None = None,
) -> MultiTaskReplayBuffer:
    """A TorchRL replay buffer over all tasks, holding ``capacity`` transitions in total.

    It stores ``[time, task]`` and takes the collector's ``[T, steps]`` batches as they come;
    a flattened batch (``batch.reshape(-1)``) is refused with a clear error (see
    :class:`MultiTaskReplayBuffer`).

    Keyword Args:
        num_tasks: T, the env's batch size; the storage is ``[capacity // T, T]``.
        capacity: total number of transitions (default 1M, the reference's FIFO size).
        batch_size: transitions per ``sample()``.
        sampler: ``"task_balanced"`` (default; equal count per task, task-major) or
            ``"uniform"``.
        storage: ``"tensor"`` (``LazyTensorStorage``, in memory) or ``"memmap"``
            (``LazyMemmapStorage``, on disk under ``scratch_dir``; for buffers larger than RAM).
        scratch_dir: folder of the memmap storage (a temporary one if ``None``).
        device: storage device.
        prefetch: number of batches prefetched in a background thread (``None``: none).

    Raises:
        ValueError: on an unknown sampler / storage, a capacity smaller than T, or a
            task-balanced batch size not divisible by T.
    """
    if num_tasks < 1:
        raise ValueError(f"num_tasks must be >= 1, got {num_tasks}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler={sampler!r} is not allowed: expected one of {list(SAMPLERS)}")
    if storage not in STORAGES:
        raise ValueError(f"storage={storage!r} is not allowed: expected one of {list(STORAGES)}")
    if capacity < num_tasks:
        raise ValueError(
            f"capacity ({capacity}) must be at least the number of tasks ({num_tasks})"
        )
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if sampler == "task_balanced" and batch_size % num_tasks:
        raise ValueError(
            f"task-balanced batches need batch_size divisible by the number of tasks "
            f"({num_tasks}), got {batch_size}"
        )
    if storage == "tensor":
        store = LazyTensorStorage(capacity, ndim=2, device=device)
    else:
        store = LazyMemmapStorage(capacity, ndim=2, device=device, scratch_dir=scratch_dir)
    smp = TaskBalancedSampler(num_tasks) if sampler == "task_balanced" else RandomSampler()
    return MultiTaskReplayBuffer(
        num_tasks=num_tasks, storage=store, sampler=smp, batch_size=batch_size, prefetch=prefetch
    )


def make_collector(
    env: EnvBase,
    policy: TensorDictModule | None = None,
    *,
    frames_per_batch: int,
    total_frames: int = -1,
    init_random_frames: int = 0,
    device: str | torch.device | None = None,
    replay_buffer: ReplayBuffer | None = None,
) -> Collector:
    """A TorchRL ``Collector`` over the batched multi-task env.

    Uniform random actions (from the env's action spec) for the first ``init_random_frames``
    frames, then ``policy``. Frames count transitions over all tasks: one vector-env step of
    MT10 is 10 frames.

    Keyword Args:
        frames_per_batch: frames per yielded batch (a multiple of T); batches are ``[T, steps]``.
        total_frames: stop after this many frames (-1: never).
        init_random_frames: frames collected with random actions first.
        device: collector device (default: the env's). Giving the collector the env's device
            keeps its per-step tensordicts on that device instead of clearing it and casting
            them back before every env step.
        replay_buffer: if given, the collector writes into it and yields ``None``.
    """
    num_tasks = env.batch_size.numel()
    if frames_per_batch < 1 or frames_per_batch % num_tasks:
        raise ValueError(
            f"frames_per_batch must be a positive multiple of the number of tasks ({num_tasks}), "
            f"got {frames_per_batch}"
        )
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random_frames,
        device=env.device if device is None else device,
        replay_buffer=replay_buffer,
        # Our policies need no env transform (no recurrent state, no InitTracker).
        auto_register_policy_transforms=False,
    )
