"""Asynchronous collection (``collector=async``): worker processes step shares of the tasks
while the main process updates; their batches are put back together into ``[T, steps]``."""

from __future__ import annotations

import functools
import multiprocessing
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from recipe_utils import compose_config, load_recipe
from tensordict import TensorDict
from test_faults import _train_cli, _wait_for
from torchrl.envs.transforms import Transform

from ptsl_torchrl import keys
from ptsl_torchrl.builders import make_agent, make_worker_env_fns
from ptsl_torchrl.checkpoint import load_checkpoint
from ptsl_torchrl.config import ConfigError
from ptsl_torchrl.data import (
    CollectorWorkerError,
    make_collector,
    make_replay_buffer,
    split_tasks,
)
from ptsl_torchrl.envs import make_metaworld_env
from ptsl_torchrl.run_state import BufferState

train_recipe = load_recipe("train")

TASKS = ["reach-v3", "drawer-close-v3"]
EPISODE = 10


def tiny(run_dir: Path, *extra: str) -> list[str]:
    """A 2-task, 40-step async run: 2 workers, 5 steps per round, checkpoints every 20 steps."""
    return [
        "env.benchmark=[reach-v3,drawer-close-v3]",
        "model=mtsac",
        "model.hidden_dim=16",
        "logger=csv",
        f"run_dir={run_dir}",
        "progress=false",
        f"env.max_episode_steps={EPISODE}",
        "total_steps=40",
        "eval_every=0",
        "checkpoint_every=20",
        "algo.init_random_steps=10",
        "algo.batch_size=20",
        "algo.env_steps_per_batch=5",
        "logger.log_every=10",
        "threads=1",
        "collector=async",
        "collector.num_workers=2",
        *extra,
    ]


def worker_processes() -> list:
    """Live child processes of this process (TorchRL's collector workers among them)."""
    return multiprocessing.active_children()


@pytest.fixture
def no_env(monkeypatch):
    """Fail the test if an env is built."""
    import ptsl_torchrl.envs.metaworld as mw

    monkeypatch.setattr(mw, "_cached_tasks", lambda *a: pytest.fail("an env was built"))


class _Deadline:
    """Raise TimeoutError in the main thread after ``seconds`` (a hang fails, never blocks)."""

    def __init__(self, seconds: int) -> None:
        self.seconds = seconds

    def __enter__(self) -> None:
        def fail(signum, frame):
            raise TimeoutError(f"no result within {self.seconds} s")

        self.previous = signal.signal(signal.SIGALRM, fail)
        signal.alarm(self.seconds)

    def __exit__(self, *exc) -> None:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, self.previous)


# ---- config: bad values fail before any work


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("collector.num_workers=0", "collector.num_workers must be a positive integer"),
        ("collector.num_workers=3", r"collector.num_workers=3 must be at most .* tasks \(2\)"),
        ("collector.kind=threads", r"collector.kind='threads'.*\['serial', 'async'\]"),
        ("collector.weight_sync_every=0", "collector.weight_sync_every must be a positive"),
        ("+collector.workers=2", "collector.workers.*num_workers"),
    ],
)
def test_bad_collector_value_fails_before_any_work(tmp_path, no_env, override, match):
    run_dir = tmp_path / "run"
    with pytest.raises(ConfigError, match=match):
        train_recipe.train(compose_config(tiny(run_dir, override)))
    assert not run_dir.exists()


def test_serial_is_the_default_collector():
    cfg = compose_config([])
    assert cfg.collector.kind == "serial"


def test_split_tasks_gives_contiguous_balanced_shares():
    assert split_tasks(50, 3) == [(0, 17), (17, 34), (34, 50)]
    assert split_tasks(10, 10) == [(i, i + 1) for i in range(10)]
    assert split_tasks(2, 1) == [(0, 2)]
    for bad in (0, 3):
        with pytest.raises(ValueError, match="num_workers"):
            split_tasks(2, bad)


# ---- the env of a worker: its rows of the full env


@pytest.mark.parametrize("goals", ["resample", "cycle"])
def test_sliced_env_equals_the_full_env_rows(goals):
    kwargs = {"goals": goals, "max_episode_steps": 5, "one_hot": True, "seed": 3}
    full = make_metaworld_env(TASKS, **kwargs)
    parts = [make_metaworld_env(TASKS, task_slice=(i, i + 1), **kwargs) for i in range(2)]
    try:
        assert [p.base_env.task_names for p in parts] == [[t] for t in TASKS]
        assert [p.base_env.task_ids for p in parts] == [[0], [1]]
        assert all(p.observation_spec[keys.OBSERVATION].shape == (1, 41) for p in parts)
        for _ in range(3):  # three episodes: the goals of every reset, then a few steps
            td_full = full.reset()
            td_parts = [p.reset() for p in parts]
            assert full.base_env.goal_indices() == [
                g for p in parts for g in p.base_env.goal_indices()
            ]
            for _ in range(2):
                cat = torch.cat(td_parts, 0)
                for key in (keys.OBSERVATION, keys.TASK_ID):
                    torch.testing.assert_close(cat[key], td_full[key], rtol=0, atol=0)
                action = torch.rand(2, 4) * 2 - 1
                td_full = full.step(td_full.set(keys.ACTION, action))["next"]
                td_parts = [
                    p.step(td.set(keys.ACTION, action[i : i + 1]))["next"]
                    for i, (p, td) in enumerate(zip(parts, td_parts, strict=True))
                ]
                cat = torch.cat(td_parts, 0)
                for key in (keys.OBSERVATION, keys.REWARD, keys.TASK_ID):
                    torch.testing.assert_close(cat[key], td_full[key], rtol=0, atol=0)
    finally:
        for env in (full, *parts):
            env.close()


def test_skip_goals_starts_the_schedule_episodes_in():
    kwargs = {"goals": "resample", "max_episode_steps": 5, "seed": 3}
    full = make_metaworld_env(TASKS, **kwargs)
    later = make_metaworld_env(TASKS, task_slice=(1, 2), skip_goals=3, **kwargs)
    try:
        goals = []
        for _ in range(4):
            full.reset()
            goals.append(full.base_env.goal_indices()[1])
        later.reset()
        assert later.base_env.goal_indices() == [goals[3]]
    finally:
        full.close()
        later.close()


# ---- the collector itself: weights reach the workers only through a sync


@pytest.mark.slow
def test_workers_act_with_stale_weights_until_a_sync_every_k_updates():
    """Each batch holds the workers' action means (``loc``): recomputed from the batch's
    observations with the main actor, they show which weights a worker acted with."""
    cfg = compose_config(tiny(Path("unused")))
    env = make_metaworld_env(TASKS, goals="resample", max_episode_steps=EPISODE, seed=1)
    actor, _ = make_agent(cfg, env)
    env.close()
    slices = split_tasks(2, 2)
    collector = make_collector(
        make_worker_env_fns(cfg, slices),
        actor,
        kind="async",
        frames_per_batch=2 * 5,
        task_slices=slices,
        weight_sync_every=2,
        task_names=TASKS,
    )
    old = TensorDict.from_module(actor).clone()

    def acted_with(batch, weights) -> bool:
        with weights.to_module(actor), torch.no_grad():
            loc = actor(batch.select(keys.OBSERVATION, keys.TASK_ID).clone())["loc"]
        return torch.allclose(loc, batch["loc"], atol=1e-5)

    try:
        with _Deadline(300):
            rounds = iter(collector)
            first = next(rounds)
            assert acted_with(first, old)  # the initial weights reached the workers
            with torch.no_grad():  # an optimizer step, in place
                for p in actor.parameters():
                    p.add_(0.1)
            new = TensorDict.from_module(actor).clone()
            for _ in range(3):  # in place changes never reach the workers by themselves
                batch = next(rounds)
                assert acted_with(batch, old) and not acted_with(batch, new)
            assert collector.note_updates(1) is False  # 1 < K=2: no sync yet
            for _ in range(2):
                batch = next(rounds)
                assert acted_with(batch, old) and not acted_with(batch, new)
            assert collector.note_updates(1) is True and collector.weight_syncs == 1
            # Rounds already collected or in flight at the sync may use the old weights;
            # from the first round acting with the new ones, every round does.
            seen = [acted_with(next(rounds), new) for _ in range(6)]
            assert any(seen)
            assert all(seen[seen.index(True) :])
    finally:
        collector.shutdown()
    assert worker_processes() == []


# ---- a whole run: every transition once, resume, no worker left


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory):
    """Halted after its checkpoint at step 20, then resumed to step 40."""
    run_dir = tmp_path_factory.mktemp("async") / "run"
    extra = ("collector.weight_sync_every=10",)  # 5 updates per round: a sync every 2 rounds
    with _Deadline(600):
        halted = train_recipe.train(compose_config(tiny(run_dir, *extra)), halt_after_step=20)
        children_after_halt = worker_processes()
        done = train_recipe.train(compose_config(tiny(run_dir, *extra, "resume=true")))
    return {
        "halted": halted,
        "done": done,
        "children_after_halt": children_after_halt,
        "children_after_done": worker_processes(),
        "state": load_checkpoint(run_dir / "checkpoint.pt"),
        "run_dir": run_dir,
    }


@pytest.mark.slow
def test_resumed_async_run_reaches_total_steps_with_right_counters(resumed_run):
    assert resumed_run["halted"]["env_steps"] == 20
    assert resumed_run["halted"]["updates"] == 10  # steps 15 and 20, 5 updates each
    done, state = resumed_run["done"], resumed_run["state"]
    assert done["env_steps"] == 40 and done["stopped_by"] is None
    assert done["updates"] == 30 == state["counters"]["updates"]
    assert state["counters"]["env_steps"] == 40
    assert state["run"]["collector"] == "async"
    assert state["collector"]["frames"] == 2 * 40
    # weight_sync_every=10: after the rounds of steps 20 (first run), 30 and 40 (resumed run)
    assert state["collector"]["weight_syncs"] == 3
    # the time of the weight pushes and how far the fastest worker runs ahead are logged
    scalars = next((resumed_run["run_dir"] / "csv").glob("*/scalars"))
    assert (scalars / "time" / "weight_sync.csv").is_file()
    lags = (scalars / "train" / "worker_lag.csv").read_text().splitlines()
    assert lags and all(int(float(row.split(",")[1])) >= 0 for row in lags)


@pytest.mark.slow
def test_every_transition_lands_in_the_buffer_once_with_its_task_id(resumed_run):
    buffer = resumed_run["state"]["replay_buffer"]
    assert buffer["rows"] == 40  # 40 steps of each task, nothing lost, nothing twice
    data = TensorDict(buffer["data"]).auto_batch_size_(batch_dims=2)  # [time, task]
    assert data.shape == (40, 2)
    torch.testing.assert_close(data[keys.TASK_ID], torch.tensor([[0, 1]] * 40))
    torch.testing.assert_close(data["next", keys.TASK_ID], torch.tensor([[0, 1]] * 40))
    obs, next_obs = data[keys.OBSERVATION], data["next", keys.OBSERVATION]
    done = data["next", keys.DONE].squeeze(-1)
    # Each task's transitions follow each other: a step starts where the one before ended,
    # except after an episode's end (every 10 steps, where the workers' episodes end).
    assert done.sum(0).tolist() == [4, 4]
    assert done[EPISODE - 1 :: EPISODE].all()
    continues = ~done[:-1]
    torch.testing.assert_close(obs[1:][continues], next_obs[:-1][continues], rtol=0, atol=0)
    # ... and no two steps are the same transition
    flat = torch.cat([obs, next_obs], -1).reshape(80, -1)
    assert torch.unique(flat, dim=0).shape[0] == 80


@pytest.mark.slow
def test_task_balanced_sampler_sees_every_task(resumed_run):
    rb = make_replay_buffer(num_tasks=2, capacity=200, batch_size=20)
    BufferState(rb).load_state_dict(resumed_run["state"]["replay_buffer"])
    sample = rb.sample()
    assert sample[keys.TASK_ID].tolist() == [0] * 10 + [1] * 10  # every task, task-major
    torch.testing.assert_close(sample["next", keys.TASK_ID], sample[keys.TASK_ID])


@pytest.mark.slow
def test_no_worker_survives_the_run(resumed_run):
    assert resumed_run["children_after_halt"] == []
    assert resumed_run["children_after_done"] == []


@pytest.mark.slow
def test_an_exception_in_the_main_process_leaves_no_worker(tmp_path, monkeypatch):
    def failing_update(*args, **kwargs):
        def update(sample):
            raise RuntimeError("update failed")

        return update

    monkeypatch.setattr(train_recipe, "make_sac_update", failing_update)
    with _Deadline(300), pytest.raises(RuntimeError, match="update failed"):
        train_recipe.train(compose_config(tiny(tmp_path / "run")))
    assert worker_processes() == []


# ---- a worker that fails


class _FailAfter(Transform):
    """Raises inside the env's step after ``steps`` steps (a simulator that breaks)."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps
        self.count = 0

    def _step(self, tensordict, next_tensordict):
        self.count += 1
        if self.count > self.steps:
            raise RuntimeError("simulated simulator failure")
        return next_tensordict


def _failing_env(make_env, steps: int):
    env = make_env()
    env.append_transform(_FailAfter(steps))
    return env


@pytest.mark.slow
def test_a_failing_worker_stops_the_run_with_a_clear_error_and_a_checkpoint(tmp_path, monkeypatch):
    real = train_recipe.make_worker_env_fns

    def with_failing_worker(cfg, slices, **kwargs):
        fns = real(cfg, slices, **kwargs)
        fns[1] = functools.partial(_failing_env, fns[1], 27)  # fails in its 28th step
        return fns

    monkeypatch.setattr(train_recipe, "make_worker_env_fns", with_failing_worker)
    run_dir = tmp_path / "run"
    with _Deadline(300), pytest.raises(CollectorWorkerError) as info:
        train_recipe.train(compose_config(tiny(run_dir)))
    message = str(info.value)
    assert "worker 1 (tasks 1..1: drawer-close-v3)" in message
    assert "Checkpoint of env step 25" in message and "resume=true" in message
    state = load_checkpoint(run_dir / "checkpoint.pt")
    # the last complete round: steps 1-25 of both tasks, with their updates
    assert state["counters"]["env_steps"] == 25 and state["replay_buffer"]["rows"] == 25
    assert state["counters"]["updates"] == 15
    assert worker_processes() == []
    # and the run continues from it
    done = train_recipe.train(compose_config(tiny(run_dir, "resume=true")))
    assert done["env_steps"] == 40 and done["updates"] == 30
    assert worker_processes() == []


# ---- the script: spawned workers, signals


def _children(pid: int) -> list[int]:
    """Pids of the live child processes of ``pid`` (Linux /proc)."""
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(
                line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line
            )
        except OSError:
            continue
        if fields.get("PPid", "").strip() == str(pid) and not fields["State"].startswith("Z"):
            found.append(int(status.parent.name))
    return sorted(found)


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_for_workers(proc: subprocess.Popen, count: int, timeout: float = 300) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()[1]}")
        # TorchRL's workers, and the resource tracker of multiprocessing's spawn
        children = _children(proc.pid)
        if len(children) >= count:
            return children
        time.sleep(0.2)
    proc.kill()
    raise AssertionError("the workers did not start")


@pytest.mark.slow
def test_script_stops_on_a_signal_with_a_checkpoint_and_leaves_no_worker(tmp_path):
    """recipes/train.py itself (spawned workers need its main guard): SIGTERM to the main
    process stops the run at an episode end with a checkpoint; every worker is gone."""
    run_dir = tmp_path / "run"
    proc = _train_cli(tiny(run_dir, "total_steps=400"), tmp_path)
    try:
        _wait_for(run_dir / "checkpoint.pt", proc)  # past the first checkpoint (step 20)
        children = _wait_for_workers(proc, 2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "stopped by SIGTERM" in err
    stopped_at = load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"]
    assert stopped_at % EPISODE == 0 and 20 <= stopped_at < 400
    deadline = time.monotonic() + 30
    while any(_alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in children if _alive(pid)]


@pytest.mark.slow
def test_a_killed_worker_stops_the_script_with_exit_code_1_and_a_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    proc = _train_cli(tiny(run_dir, "total_steps=400"), tmp_path)
    try:
        _wait_for(run_dir / "checkpoint.pt", proc)
        children = _wait_for_workers(proc, 2)
        workers = [pid for pid in children if "spawn_main" in _cmdline(pid)]
        assert len(workers) >= 2, [_cmdline(pid) for pid in children]
        os.kill(workers[-1], signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: collector worker ") and "stopped with exit code -9" in last
    assert "resume=true" in last
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["counters"]["env_steps"] >= 20
    assert state["replay_buffer"]["rows"] == state["counters"]["env_steps"]
    assert not [pid for pid in children if _alive(pid)]


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.slow
def test_random_actions_come_first_counted_over_all_workers(resumed_run):
    """init_random_steps=10 of 2 tasks: 20 frames, 4 worker batches of 5 steps. TorchRL decides
    at each delivered batch from the frames delivered by all workers, and every worker's first
    batch is random: 4 random batches plus the one of the other worker still in flight."""
    data = TensorDict(resumed_run["state"]["replay_buffer"]["data"]).auto_batch_size_(2)
    random = (data["loc"] == 0).all(-1)  # random actions leave the policy's outputs empty
    assert random[:5].all()  # the first batch of every worker
    assert not random[20:].any()  # the resumed run is past the random phase
    assert random.sum().item() == 5 * 5
    assert random.reshape(8, 5, 2).all(1).sum().item() == 5  # whole batches
