from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ptsl_torchrl import keys
from ptsl_torchrl.data import TaskBalancedSampler, make_collector, make_replay_buffer


def _fake_batch(num_tasks: int, steps: int, start: int = 0) -> TensorDict:
    """A collector-shaped [T, steps] batch whose observation encodes (task, time)."""
    task = torch.arange(num_tasks).unsqueeze(-1).expand(num_tasks, steps)
    time = torch.arange(start, start + steps).expand(num_tasks, steps)
    return TensorDict(
        {
            keys.OBSERVATION: (task * 1000 + time).float().unsqueeze(-1),
            keys.TASK_ID: task,
            keys.NEXT: {keys.TASK_ID: task},
        },
        batch_size=[num_tasks, steps],
    )


def test_collector_to_buffer_round_trip_preserves_task_ids(mt10_fixed_env):
    rb = make_replay_buffer(num_tasks=10, capacity=200, batch_size=40)
    collector = make_collector(
        mt10_fixed_env, None, frames_per_batch=30, total_frames=60, init_random_frames=60
    )
    for batch in collector:
        assert batch.batch_size == (10, 3)
        rb.extend(batch)
    collector.shutdown()
    assert len(rb) == 60
    sample = rb.sample()
    assert torch.equal(sample[keys.TASK_ID], sample[keys.NEXT, keys.TASK_ID])
    # Each stored row keeps its own task's data: the one-hot-free observation of task i was
    # produced by sub-env i, whose task id is i.
    stored = rb.storage[:]
    assert torch.equal(stored[keys.TASK_ID], torch.arange(10).expand(6, 10))


def test_collector_device_defaults_to_the_env_device(mt10_fixed_env):
    collector = make_collector(
        mt10_fixed_env, None, frames_per_batch=10, total_frames=10, init_random_frames=10
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.device == mt10_fixed_env.device
    assert batch[keys.NEXT].device == mt10_fixed_env.device


def test_task_balanced_sampler_equal_counts_task_major():
    rb = make_replay_buffer(num_tasks=5, capacity=100, batch_size=15)
    rb.extend(_fake_batch(5, 7))
    sample = rb.sample()
    expected = torch.arange(5).repeat_interleave(3)
    assert torch.equal(sample[keys.TASK_ID], expected)
    # The data really comes from the right task's column.
    task_of_obs = (sample[keys.OBSERVATION].squeeze(-1) // 1000).long()
    assert torch.equal(task_of_obs, expected)


def test_task_balanced_after_wraparound():
    rb = make_replay_buffer(num_tasks=2, capacity=8, batch_size=64)
    rb.extend(_fake_batch(2, 3, start=0))
    rb.extend(_fake_batch(2, 3, start=3))  # 12 frames into 8 slots: oldest overwritten
    sample = rb.sample()
    time = sample[keys.OBSERVATION].squeeze(-1) % 1000
    assert time.min() >= 2  # rows 0-1 were overwritten by times 4-5
    assert torch.equal(sample[keys.TASK_ID], torch.arange(2).repeat_interleave(32))


def test_uniform_sampler_covers_tasks():
    rb = make_replay_buffer(num_tasks=4, capacity=100, batch_size=400, sampler="uniform")
    rb.extend(_fake_batch(4, 5))
    ids = rb.sample()[keys.TASK_ID]
    assert set(ids.tolist()) == {0, 1, 2, 3}


def test_memmap_storage(tmp_path):
    rb = make_replay_buffer(
        num_tasks=3, capacity=30, batch_size=6, storage="memmap", scratch_dir=str(tmp_path)
    )
    rb.extend(_fake_batch(3, 4))
    assert torch.equal(rb.sample()[keys.TASK_ID], torch.tensor([0, 0, 1, 1, 2, 2]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sampler": "prioritized"}, "task_balanced"),
        ({"storage": "disk"}, "memmap"),
        ({"batch_size": 7}, "divisible"),
        ({"capacity": 2}, "capacity"),
        ({"num_tasks": 0}, "num_tasks"),
    ],
)
def test_replay_buffer_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_replay_buffer(**{"num_tasks": 5, "capacity": 100, "batch_size": 10, **kwargs})


@pytest.mark.parametrize("sampler", ["task_balanced", "uniform"])
# TorchRL warns about add() of a batch that is not one element; here one step of every task is.
@pytest.mark.filterwarnings("ignore:Using `add\\(\\)` with a TensorDict:UserWarning")
def test_replay_buffer_refuses_a_flattened_batch(sampler):
    rb = make_replay_buffer(num_tasks=4, capacity=100, batch_size=8, sampler=sampler)
    with pytest.raises(ValueError, match=r"batch size \[T, steps\] with T=4 .* got \[20\]"):
        rb.extend(_fake_batch(4, 5).reshape(-1))
    with pytest.raises(ValueError, match=r"got \[3, 5\]"):
        rb.extend(_fake_batch(3, 5))  # three tasks into a four-task buffer
    assert len(rb) == 0
    rb.extend(_fake_batch(4, 5))
    rb.add(_fake_batch(4, 1)[:, 0])  # one step of every task
    assert len(rb) == 24
    with pytest.raises(ValueError, match=r"batch size \[T\] with T=4"):
        rb.add(_fake_batch(4, 2).reshape(-1))
    assert torch.equal(rb.storage[:][keys.TASK_ID], torch.arange(4).expand(6, 4))


def test_sampler_rejects_flat_storage():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = ReplayBuffer(storage=LazyTensorStorage(20), sampler=TaskBalancedSampler(2), batch_size=4)
    rb.extend(_fake_batch(2, 3).reshape(-1))
    with pytest.raises(ValueError, match=r"\[time, task\]"):
        rb.sample()
