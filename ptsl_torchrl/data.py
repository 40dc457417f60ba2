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

import signal
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector, MultiAsyncCollector
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ReplayBuffer,
)
from torchrl.data.replay_buffers import RandomSampler, Sampler, Storage
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from ptsl_torchrl import keys

__all__ = [
    "COLLECTOR_KINDS",
    "SAMPLERS",
    "STORAGES",
    "AsyncRoundCollector",
    "CollectorWorkerError",
    "MultiTaskReplayBuffer",
    "TaskBalancedSampler",
    "make_collector",
    "make_replay_buffer",
    "split_tasks",
]

SAMPLERS = ("task_balanced", "uniform")
STORAGES = ("tensor", "memmap")
#: ``serial``: the batched env is stepped in the main process, between update rounds.
#: ``async``: worker processes step shares of the tasks while the main process updates.
COLLECTOR_KINDS = ("serial", "async")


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
    env: EnvBase | Sequence[Callable[[], EnvBase]],
    policy: TensorDictModule | None = None,
    *,
    kind: Literal["serial", "async"] = "serial",
    frames_per_batch: int,
    total_frames: int = -1,
    init_random_frames: int = 0,
    device: str | torch.device | None = None,
    replay_buffer: ReplayBuffer | None = None,
    task_slices: Sequence[tuple[int, int]] | None = None,
    weight_sync_every: int = 1,
    task_names: Sequence[str] | None = None,
) -> Collector | AsyncRoundCollector:
    """A collector over the multi-task env that yields ``[T, steps]`` batches.

    ``kind="serial"``: a TorchRL ``Collector`` over the batched env ``env``, stepped in this
    process. ``kind="async"``: an :class:`AsyncRoundCollector`, TorchRL's
    ``MultiAsyncCollector`` over one worker process per entry of ``env`` (env factories, worker
    ``i`` runs the tasks ``task_slices[i]``), whose per-worker batches are put back together into
    the same ``[T, steps]`` batches.

    Uniform random actions (from the env's action spec) for the first ``init_random_frames``
    frames, then ``policy``. Frames count transitions over all tasks: one vector-env step of
    MT10 is 10 frames.

    Keyword Args:
        kind: ``"serial"`` (default) or ``"async"``.
        frames_per_batch: frames per yielded batch (a multiple of T); batches are ``[T, steps]``.
        total_frames: stop after this many frames (-1: never).
        init_random_frames: frames collected with random actions first (async: counted over
            all workers, see :class:`AsyncRoundCollector`).
        device: collector device (default: the env's). Giving the collector the env's device
            keeps its per-step tensordicts on that device instead of clearing it and casting
            them back before every env step.
        replay_buffer: if given, the collector writes into it and yields ``None`` (serial only).
        task_slices: async only: ``(start, stop)`` task range of every worker, contiguous and
            in order, covering ``0 .. T-1`` (:func:`split_tasks`).
        weight_sync_every: async only: push the policy's weights to the workers once this many
            updates were made since the last push (see :meth:`AsyncRoundCollector.note_updates`).
        task_names: async only: the T task names, to name a failed worker's tasks.
    """
    if kind not in COLLECTOR_KINDS:
        raise ValueError(f"kind={kind!r} is not allowed: expected one of {list(COLLECTOR_KINDS)}")
    if kind == "async":
        if replay_buffer is not None:
            raise ValueError("kind='async' yields its batches: it takes no replay_buffer")
        if task_slices is None:
            raise ValueError("kind='async' needs task_slices, one (start, stop) per env factory")
        return AsyncRoundCollector(
            list(env),
            policy,
            task_slices=task_slices,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            init_random_frames=init_random_frames,
            weight_sync_every=weight_sync_every,
            task_names=task_names,
        )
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


def split_tasks(num_tasks: int, num_workers: int) -> list[tuple[int, int]]:
    """Contiguous ``(start, stop)`` shares of ``num_tasks`` tasks over ``num_workers`` workers.

    Shares differ by at most one task, the larger ones first (MT50 over 3 workers: 17, 17, 16).

    Raises:
        ValueError: unless ``1 <= num_workers <= num_tasks``.
    """
    if not 1 <= num_workers <= num_tasks:
        raise ValueError(
            f"num_workers must be in [1, {num_tasks}] (the number of tasks), got {num_workers}"
        )
    base, extra = divmod(num_tasks, num_workers)
    slices, start = [], 0
    for i in range(num_workers):
        stop = start + base + (i < extra)
        slices.append((start, stop))
        start = stop
    return slices


class CollectorWorkerError(RuntimeError):
    """A collector worker process stopped (an exception in its env, or it was killed)."""


def _ignore_stop_signals() -> None:
    # Runs first in every worker: a Ctrl-C (sent to the whole process group) or a SIGTERM /
    # SIGUSR2 is for the main process, which stops the run at an episode end and then shuts
    # the workers down itself.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2):
        signal.signal(sig, signal.SIG_IGN)


class _TaskShareCollector(MultiAsyncCollector):
    """TorchRL's ``MultiAsyncCollector`` whose workers collect different numbers of frames.

    Worker ``i`` steps a ``[T_i]`` env; for every worker to make the same number of env steps per
    batch it collects ``T_i * steps`` frames (``MultiAsyncCollector`` would give each worker the
    same frame count).
    """

    def __init__(self, *args: Any, worker_frames: Sequence[int], **kwargs: Any) -> None:
        self.worker_frames = [int(f) for f in worker_frames]  # read while the workers start
        super().__init__(*args, **kwargs)

    def frames_per_batch_worker(self, *, worker_idx: int | None = None) -> int:
        if worker_idx is None:
            return sum(self.worker_frames)
        return self.worker_frames[worker_idx]


class AsyncRoundCollector:
    """Rounds of ``[T, steps]`` batches from worker processes that collect while the main
    process updates.

    Built on TorchRL's ``MultiAsyncCollector`` (one worker per env factory, worker ``i``
    stepping the tasks ``task_slices[i]``): it hands over one worker's ``[T_i, steps]`` batch at
    a time and tells that worker to go on collecting before handing it over. Each worker's
    batches are kept, in the order they come, until every worker has delivered one; the first
    batch of every worker is then concatenated in worker (= task) order into one ``[T, steps]``
    batch, what the serial collector yields, and yielded. Every collected batch is yielded
    once, in the round of its rank among its worker's batches; a worker ahead of the others
    (fewer or lighter tasks) waits in this queue, so it may run a few batches ahead.

    Weights: the workers act with their own copy of the policy's weights (TorchRL's
    ``SharedMemWeightSyncScheme(atomic=True, sync=False)``; with TorchRL's default,
    ``atomic=False``, the workers would read this process's parameters in place, so that every
    optimizer step reached them mid-rollout). The copy is refreshed by :meth:`sync_weights`,
    which :meth:`note_updates` calls once ``weight_sync_every`` updates were made since the last
    one.

    Random actions: TorchRL decides, each time a worker delivers a batch, whether its next
    batch uses random actions, from the frames delivered so far by all workers: the first
    batch of every worker is random, and the following ones while fewer than
    ``init_random_frames`` frames (over all tasks, not per worker) were delivered, whichever
    workers delivered them: a worker that delivers faster may take more random batches than a
    slower one, and the batches in flight when the count is reached are random too (up to
    ``num_workers - 1`` worker batches more than ``init_random_frames``).

    A worker that stops (an exception in its env, or killed) raises
    :class:`CollectorWorkerError` naming the worker and its tasks, within seconds.
    Call :meth:`shutdown` in any case (it is idempotent).
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], EnvBase]],
        policy: TensorDictModule | None,
        *,
        task_slices: Sequence[tuple[int, int]],
        frames_per_batch: int,
        total_frames: int = -1,
        init_random_frames: int = 0,
        weight_sync_every: int = 1,
        task_names: Sequence[str] | None = None,
    ) -> None:
        slices = [(int(a), int(b)) for a, b in task_slices]
        if len(slices) != len(env_fns) or not slices:
            raise ValueError(
                f"expected one task slice per env factory, got {len(slices)} slices for "
                f"{len(env_fns)} factories"
            )
        if slices[0][0] != 0 or any(a >= b for a, b in slices):
            raise ValueError(f"task slices must be non-empty and start at 0, got {slices}")
        if any(slices[i][1] != slices[i + 1][0] for i in range(len(slices) - 1)):
            raise ValueError(f"task slices must be contiguous and in order, got {slices}")
        num_tasks = slices[-1][1]
        if frames_per_batch < 1 or frames_per_batch % num_tasks:
            raise ValueError(
                f"frames_per_batch must be a positive multiple of the number of tasks "
                f"({num_tasks}), got {frames_per_batch}"
            )
        if weight_sync_every < 1:
            raise ValueError(f"weight_sync_every must be >= 1, got {weight_sync_every}")
        steps = frames_per_batch // num_tasks
        self.num_tasks = num_tasks
        self.task_slices = slices
        self.task_names = list(task_names) if task_names is not None else None
        self.frames_per_batch = frames_per_batch
        self.total_frames = total_frames
        self.weight_sync_every = weight_sync_every
        self.frames = 0  # frames yielded (complete rounds)
        #: batches the worker furthest ahead has delivered beyond the last yielded round
        self.lag = 0
        self.weight_syncs = 0
        self.updates_since_sync = 0
        self._worker_of_task = [w for w, (a, b) in enumerate(slices) for _ in range(a, b)]
        self._closed = False
        self.collector = _TaskShareCollector(
            list(env_fns),
            policy,
            worker_frames=[(b - a) * steps for a, b in slices],
            frames_per_batch=frames_per_batch,
            # The rounds are counted here: the workers themselves never stop, so that a worker
            # ahead of the others cannot end the run before the last round is complete.
            total_frames=-1,
            init_random_frames=init_random_frames,
            device="cpu",
            storing_device="cpu",
            # atomic: each worker keeps its own copy of the weights, replaced between two policy
            # calls on a sync; sync=False: a sync does not wait for the workers (a worker's
            # acknowledgment is awaited at the next sync).
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(sync=False, atomic=True)},
            init_fn=_ignore_stop_signals,
            # TorchRL would otherwise set this process's thread count to (threads - workers).
            num_threads=torch.get_num_threads(),
            num_sub_threads=1,
            auto_register_policy_transforms=False,
        )

    @property
    def num_workers(self) -> int:
        return len(self.task_slices)

    def describe_worker(self, worker: int) -> str:
        """``"worker i (tasks a..b-1: names)"``, for messages."""
        start, stop = self.task_slices[worker]
        names = f": {', '.join(self.task_names[start:stop])}" if self.task_names else ""
        return f"worker {worker} (tasks {start}..{stop - 1}{names})"

    def dead_workers(self) -> list[tuple[int, int | None]]:
        """``(worker, exit code)`` of every worker process that has stopped."""
        dead = []
        for i, proc in enumerate(self.collector.procs):
            try:
                if not proc.is_alive():
                    dead.append((i, proc.exitcode))
            except ValueError:  # already closed by TorchRL: stopped, exit code unknown
                dead.append((i, None))
        return dead

    def _failure(self, dead: list[tuple[int, int | None]]) -> CollectorWorkerError:
        # Once one worker has failed TorchRL stops the others: name the failed ones.
        failed = [(i, code) for i, code in dead if code != 0]
        dead = failed or dead
        what = "; ".join(
            f"{self.describe_worker(i)} stopped"
            + (f" with exit code {code}" if code is not None else "")
            for i, code in dead
        )
        return CollectorWorkerError(
            f"collector {what} (its traceback, if any, is printed above); the run is stopped."
        )

    def check_workers(self) -> None:
        """Raise :class:`CollectorWorkerError` if a worker process has stopped."""
        dead = self.dead_workers()
        if dead:
            raise self._failure(dead)

    def __iter__(self) -> Iterator[TensorDictBase]:
        pending: list[deque[TensorDictBase]] = [deque() for _ in self.task_slices]
        batches = iter(self.collector)
        while self.total_frames < 0 or self.frames < self.total_frames:
            while not all(pending):
                try:
                    batch = next(batches)
                except Exception as err:  # TorchRL stops the other workers when one died
                    dead = self.dead_workers()
                    if not dead:
                        raise
                    raise self._failure(dead) from err
                first_task = int(batch.get(keys.TASK_ID).reshape(-1)[0])
                pending[self._worker_of_task[first_task]].append(batch)
            out = torch.cat([queue.popleft() for queue in pending], dim=0)
            self.lag = max(len(queue) for queue in pending)
            self.frames += out.numel()
            yield out

    def note_updates(self, count: int) -> bool:
        """Count ``count`` updates of the policy (one update round); push the weights to the
        workers once ``weight_sync_every`` were made since the last push. Returns whether it
        pushed."""
        self.updates_since_sync += count
        if count <= 0 or self.updates_since_sync < self.weight_sync_every:
            return False
        self.sync_weights()
        return True

    def sync_weights(self) -> None:
        """Copy the policy's current weights into the workers' copies (TorchRL's
        ``update_policy_weights_``); each worker applies them before its next policy call.

        Raises:
            CollectorWorkerError: a worker has stopped (it could not acknowledge).
        """
        self.check_workers()  # a dead worker would not acknowledge
        self.collector.update_policy_weights_()
        self.weight_syncs += 1
        self.updates_since_sync = 0

    def state_dict(self) -> dict[str, Any]:
        """Counters only: the workers' envs are not saved (a resumed run restarts them)."""
        return {"frames": self.frames, "weight_syncs": self.weight_syncs}

    def load_state_dict(self, state: dict[str, Any], strict: bool = False) -> None:
        self.frames = int(state.get("frames", 0))
        self.weight_syncs = int(state.get("weight_syncs", 0))

    def shutdown(self) -> None:
        """Stop and join every worker process (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.collector.shutdown(raise_on_error=False)
