"""Bad inputs and faults: each fails before any work with a clear message and changes no file,
and a stopped or killed run loses nothing."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from recipe_utils import ROOT, compose_config, load_recipe

from ptsl_torchrl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ptsl_torchrl.config import ConfigError

train_recipe = load_recipe("train")
evaluate_recipe = load_recipe("evaluate")

SMALL = ["env.benchmark=[reach-v3,drawer-close-v3]", "model=mtsac", "model.hidden_dim=16"]


def tiny(run_dir: Path, *extra: str) -> list[str]:
    model = [e for e in extra if e.startswith("model=")]
    return [
        *(model or SMALL[1:2]),
        SMALL[0],
        SMALL[2],
        "logger=csv",
        f"run_dir={run_dir}",
        "progress=false",
        "env.max_episode_steps=10",
        "total_steps=40",
        "eval_every=20",
        "eval_episodes=2",
        "checkpoint_every=20",
        "algo.init_random_steps=10",
        "algo.batch_size=20",
        "logger.log_every=10",
        "threads=1",
        *extra,
    ]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


@pytest.fixture
def no_env(monkeypatch):
    """Fail the test if an env is built."""
    import ptsl_torchrl.envs.metaworld as mw

    monkeypatch.setattr(mw, "_cached_tasks", lambda *a: pytest.fail("an env was built"))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished tiny run (40 steps, checkpoints at 20 and 40)."""
    run_dir = tmp_path_factory.mktemp("finished") / "run"
    train_recipe.train(compose_config(tiny(run_dir)))
    return run_dir


BAD_OVERRIDES = [
    ("+algo.batch_sise=128", "algo.batch_sise.*batch_size"),
    ("+totl_steps=100", "totl_steps.*total_steps"),
    ("+env.colour=red", "env.colour"),
    ("+logger.verbose=true", "logger.verbose"),
    ("+model.hiden_dim=3", "hiden_dim"),
    ("algo.loss_function=l3", r"algo.loss_function='l3'.*\['l1', 'l2', 'smooth_l1'\]"),
    ("algo.actor_lr=inf", "algo.actor_lr must be a finite number"),
    ("algo.critic_lr=-0.1", "algo.critic_lr must be a finite number > 0"),
    ("algo.alpha_lr=nan", "algo.alpha_lr must be a finite number"),
    ("algo.alpha_init=inf", "algo.alpha_init"),
    ("algo.utd_ratio=inf", "algo.utd_ratio"),
    ("algo.gamma=1.5", r"algo.gamma must be in \(0, 1\]"),
    ("algo.target_entropy=high", "algo.target_entropy must be 'auto' or a finite number"),
    ("algo.target_entropy=inf", "algo.target_entropy"),
    ("algo.update_order=random", r"\['sequential', 'joint'\]"),
    ("algo.sampler=prioritized", "algo.sampler"),
    ("algo.compile=maybe", "algo.compile must be true or false"),
    ("model=ptsl model.ptsl_dim=8 model.residual=both", r"model.residual='both'.*\['none', 'sum'"),
    ("model.arch=transformer", "model.arch"),
    ("model.hidden_dim=0", "model.hidden_dim must be a positive integer"),
    ("seed=-1", r"seed must be an integer in \[0, 2\*\*32\)"),
    ("seed=1.5", "seed must be an integer"),
    ("threads=-1", "threads must be a positive integer"),
    ("device=gpu0", "device='gpu0' is not a device"),
    ("eval_episodes=0", "eval_episodes must be a positive integer"),
    ("time_budget_s=0", "time_budget_s"),
    ("stop_at_success=1.5", r"stop_at_success must be in \(0, 1\]"),
    ("stop_at_success=0.9 eval_every=0", "stop_at_success=0.9 needs evaluations"),
    ("progress=2", "progress must be true or false"),
    ("env.protocol=mine", r"env.protocol='mine'.*\['paper', 'mwplus'\]"),
    ("env.goals=random", "resample"),
    ("env.benchmark=MT7", "MT7"),
    ("env.max_episode_steps=501", "env.max_episode_steps must be <= 500"),
    ("logger.backend=tensorboard", r"\['wandb', 'csv'\]"),
    ("total_steps=0", "total_steps"),
    ("algo.init_random_steps=-1", "init_random_steps"),
    ("checkpoint_every=15", "episode"),
    ("algo.batch_size=21", "divisible"),
    ("model=care model.task_embeddings_path=/no/such/file.json", "no such file"),
]
if not torch.cuda.is_available():
    BAD_OVERRIDES.append(("device=cuda", "no CUDA device is available"))


@pytest.mark.parametrize(("override", "match"), BAD_OVERRIDES)
def test_bad_value_fails_before_any_work_and_writes_nothing(tmp_path, no_env, override, match):
    run_dir = tmp_path / "run"
    cfg = compose_config(tiny(run_dir, *override.split()))
    with pytest.raises(ConfigError, match=match) as info:
        train_recipe.train(cfg)
    assert "\n" not in str(info.value)
    assert not run_dir.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("not json", "JSON"),
        ('{"reach-v3": [0.1, 0.2]}', "drawer-close"),
        ('{"reach-v3": [0.1, 0.2], "drawer-close-v3": [0.3]}', "length"),
        ('{"reach-v3": [0.1, NaN], "drawer-close-v3": [0.3, 0.4]}', "finite"),
    ],
)
def test_bad_embedding_file_fails_before_any_work(tmp_path, no_env, content, match):
    path = tmp_path / "emb.json"
    path.write_text(content)
    run_dir = tmp_path / "run"
    cfg = compose_config(tiny(run_dir, "model=care", f"model.task_embeddings_path={path}"))
    with pytest.raises(ConfigError, match="task_embeddings_path") as info:
        train_recipe.train(cfg)
    assert match.lower() in str(info.value).lower()
    assert not run_dir.exists()


def test_existing_run_dir_is_never_touched_without_resume(tmp_path, no_env):
    run_dir = tmp_path / "run"
    (run_dir / "csv").mkdir(parents=True)
    (run_dir / "csv" / "x.csv").write_text("0,1\n")
    before = snapshot(run_dir)
    with pytest.raises(ConfigError, match="already exists: pass resume=true"):
        train_recipe.train(compose_config(tiny(run_dir)))
    assert snapshot(run_dir) == before


def test_resume_of_a_finished_run_fails_before_any_work(finished_run, no_env):
    before = snapshot(finished_run)
    cfg = compose_config(tiny(finished_run, "resume=true"))
    with pytest.raises(ConfigError, match="already reached total_steps=40"):
        train_recipe.train(cfg)
    assert snapshot(finished_run) == before


def test_resume_without_checkpoint_fails(tmp_path, no_env):
    with pytest.raises(ConfigError, match="no checkpoint at"):
        train_recipe.train(compose_config(tiny(tmp_path / "run", "resume=true")))
    assert not (tmp_path / "run").exists()


def _bad_checkpoints(folder: Path, good: Path) -> dict[str, tuple[Path, str]]:
    """Broken checkpoint files and the message each must produce."""
    folder.mkdir()
    garbage = folder / "garbage.pt"
    garbage.write_bytes(os.urandom(4096))
    truncated = folder / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = folder / "foreign.pt"
    torch.save({"weight": torch.zeros(3)}, foreign)
    pickled = folder / "pickled.pt"
    torch.save({"format": object}, pickled)
    return {
        "garbage": (garbage, "cannot be read: the file is truncated, corrupt or not a torch file"),
        "truncated": (truncated, "cannot be read"),
        "foreign": (foreign, "not a checkpoint of this library"),
        "pickled": (pickled, "not plain tensors"),
    }


@pytest.mark.parametrize("kind", ["garbage", "truncated", "foreign", "pickled"])
def test_broken_checkpoint_gets_a_clear_message_before_any_env(
    finished_run, tmp_path, no_env, kind, capsys
):
    path, match = _bad_checkpoints(tmp_path / "bad", finished_run / "checkpoint.pt")[kind]
    run_dir = tmp_path / "run"
    cfg = compose_config(tiny(run_dir, "total_steps=60", f"resume={path}"))
    with pytest.raises(CheckpointError, match=match) as info:
        train_recipe.train(cfg)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert not run_dir.exists()
    # The evaluate recipe says the same in one line, with exit code 2.
    before = snapshot(finished_run)
    assert evaluate_recipe.main([str(finished_run), "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and str(path) in err and "\n" not in err
    assert snapshot(finished_run) == before


def test_other_architecture_checkpoint_is_refused(finished_run, tmp_path, no_env, capsys):
    cfg = compose_config(tiny(finished_run, "resume=true", "total_steps=60", "model.hidden_dim=32"))
    before = snapshot(finished_run)
    with pytest.raises(CheckpointError, match="written by another architecture"):
        train_recipe.train(cfg)
    # The evaluate recipe on a copy of the run whose config says another width.
    copy = tmp_path / "copy"
    shutil.copytree(finished_run, copy)
    config = (copy / "config.yaml").read_text().replace("hidden_dim: 16", "hidden_dim: 32")
    (copy / "config.yaml").write_text(config)
    assert evaluate_recipe.main([str(copy)]) == 2
    assert "does not belong to the run" in capsys.readouterr().err
    assert snapshot(finished_run) == before


def test_checkpoint_loader_refuses_a_missing_entry(tmp_path):
    path = save_checkpoint({"loss": {}}, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="incomplete"):
        load_checkpoint(path)


def test_evaluate_rejects_a_bad_device(finished_run, capsys):
    assert evaluate_recipe.main([str(finished_run), "--device", "gpu0"]) == 2
    assert "not a device" in capsys.readouterr().err


def test_checkpoint_size_grows_with_what_is_stored(tmp_path):
    """The buffer is stored up to its filled rows, not its (preallocated) capacity."""
    sizes = {}
    for steps in (20, 40):
        run_dir = tmp_path / f"r{steps}"
        train_recipe.train(compose_config(tiny(run_dir, f"total_steps={steps}")))
        sizes[steps] = (run_dir / "checkpoint.pt").stat().st_size
    state = load_checkpoint(tmp_path / "r40" / "checkpoint.pt")
    assert state["replay_buffer"]["rows"] == 40
    # 20 more rows of 2 tasks add about as much as the first 20 (networks are a fixed part).
    per_row = (sizes[40] - sizes[20]) / 20
    fixed = sizes[20] - 20 * per_row
    assert 0 < per_row < 5_000 and fixed > 0
    # A preallocated 1M-transition buffer would take > 100 MB.
    assert sizes[40] < 2_000_000


def test_stale_temp_files_of_a_killed_save_are_removed_on_resume(tmp_path):
    run_dir = tmp_path / "run"
    train_recipe.train(compose_config(tiny(run_dir)), halt_after_step=20)
    stale = run_dir / ".checkpoint.pt.tmp-12345"
    stale.write_bytes(b"partial")
    train_recipe.train(compose_config(tiny(run_dir, "resume=true")))
    assert not stale.exists()


def _csv_rows(run_dir: Path) -> dict[str, list[str]]:
    """Every scalar CSV of a run but the timing ones, as lists of rows."""
    root = next((run_dir / "csv").iterdir()) / "scalars"
    return {
        str(p.relative_to(root)): p.read_text().splitlines()
        for p in sorted(root.rglob("*.csv"))
        if p.parent.name != "time"
    }


def test_killed_between_checkpoints_resumes_exactly_without_repeated_log_rows(tmp_path):
    """A run killed at step 40 whose last checkpoint was at 20 (SIGKILL: nothing could be
    saved) resumes from 20: parameters, optimizer states and every logged value equal an
    uninterrupted run's, and no step appears twice in the logs."""
    extra = ("total_steps=60", "seed=4")
    straight = train_recipe.train(compose_config(tiny(tmp_path / "a", *extra)))
    run_dir = tmp_path / "b"
    train_recipe.train(compose_config(tiny(run_dir, *extra)), halt_after_step=20)
    at_20 = (run_dir / "checkpoint.pt").read_bytes()
    train_recipe.train(compose_config(tiny(run_dir, *extra, "resume=true")), halt_after_step=40)
    (run_dir / "checkpoint.pt").write_bytes(at_20)  # the kill came before the next save
    resumed = train_recipe.train(compose_config(tiny(run_dir, *extra, "resume=true")))
    assert resumed["env_steps"] == 60 and resumed["updates"] == straight["updates"]
    _assert_same_state(straight["loss"], resumed["loss"])
    assert _csv_rows(run_dir) == _csv_rows(tmp_path / "a")
    for rows in _csv_rows(run_dir).values():
        steps = [int(float(r.split(",")[0])) for r in rows]
        assert steps == sorted(set(steps))
    a = load_checkpoint(tmp_path / "a" / "checkpoint.pt")
    b = load_checkpoint(run_dir / "checkpoint.pt")
    wall = "elapsed_s"  # the loop's wall time differs from run to run
    assert {k: v for k, v in a["counters"].items() if k != wall} == {
        k: v for k, v in b["counters"].items() if k != wall
    }
    assert b["counters"][wall] > 0
    for name in ("actor", "critic", "alpha"):
        _assert_equal_nested(a["optimizers"][name], b["optimizers"][name])
    # Trajectory ids continue across the resume instead of starting at 0 again (the resumed
    # collector opens one new trajectory per task).
    ids_a = int(a["collector"]["traj_pool"]["traj_id"])
    ids_b = int(b["collector"]["traj_pool"]["traj_id"])
    assert ids_a <= ids_b <= ids_a + 2


def _assert_same_state(expected_loss, got_loss) -> None:
    expected, got = expected_loss.state_dict(), got_loss.state_dict()
    assert expected.keys() == got.keys()
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0, msg=key)


def _assert_equal_nested(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_equal_nested(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_equal_nested(x, y)
    elif isinstance(a, torch.Tensor):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    else:
        assert a == b


def _train_cli(args: list[str], cwd: Path, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "WANDB_MODE": "offline"}
    env.pop("HYDRA_FULL_ERROR", None)
    env.update(kwargs.pop("env", {}))
    return subprocess.Popen(
        [sys.executable, str(ROOT / "recipes" / "train.py"), *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def test_cli_bad_value_is_one_line_with_exit_code_2(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    proc = _train_cli(tiny(Path("run"), "+algo.batch_sise=128"), work)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith("error: unknown config key 'algo.batch_sise'")
    assert "Traceback" not in err
    assert list(work.iterdir()) == []  # no run dir, no .hydra, no log file
    # HYDRA_FULL_ERROR=1 shows the traceback.
    proc = _train_cli(tiny(Path("run"), "algo.actor_lr=inf"), work, env={"HYDRA_FULL_ERROR": "1"})
    _, err = proc.communicate(timeout=300)
    assert proc.returncode != 0 and "Traceback" in err and "algo.actor_lr" in err
    assert list(work.iterdir()) == []


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()[1]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"{path} did not appear")
        time.sleep(0.05)


@pytest.mark.parametrize(
    "sig",
    [
        signal.SIGTERM,
        pytest.param(signal.SIGINT, marks=pytest.mark.slow),
        pytest.param(signal.SIGUSR2, marks=pytest.mark.slow),
    ],
)
def test_signal_stops_with_a_checkpoint_and_resume_is_exact(tmp_path, sig):
    """A real signal to a real training process: it finishes the episode, checkpoints and exits
    with 128 + the signal's number; the resumed run equals an uninterrupted one bit for bit."""
    run_dir = tmp_path / "run"
    extra = ("seed=5", "checkpoint_every=20", "eval_every=0")
    proc = _train_cli(tiny(run_dir, *extra, "total_steps=400"), tmp_path)
    _wait_for(run_dir / "checkpoint.pt", proc)  # past the first checkpoint (step 20)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + int(sig), err
    assert f"{sig.name} received" in err and f"stopped by {sig.name}" in err
    stopped_at = load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"]
    assert stopped_at % 10 == 0 and 20 <= stopped_at < 400
    total = f"total_steps={stopped_at + 20}"
    resumed = train_recipe.train(compose_config(tiny(run_dir, *extra, total, "resume=true")))
    straight = train_recipe.train(compose_config(tiny(tmp_path / "straight", *extra, total)))
    assert resumed["updates"] == straight["updates"]
    _assert_same_state(straight["loss"], resumed["loss"])


def test_run_meta_and_config_are_written_atomically(finished_run):
    meta = json.loads((finished_run / "run_meta.json").read_text())
    assert meta["task_names"] == ["reach-v3", "drawer-close-v3"]
    assert not [p for p in finished_run.iterdir() if ".tmp-" in p.name]


def test_signal_before_the_loop_stops_at_the_first_episode_end(tmp_path, monkeypatch):
    """A stop signal that arrives while the envs are built (before any step) is kept: the run
    stops at the end of its first episode, with a checkpoint."""
    real = train_recipe.make_envs

    def make_envs_then_signal(cfg):
        envs = real(cfg)
        os.kill(os.getpid(), signal.SIGTERM)
        return envs

    monkeypatch.setattr(train_recipe, "make_envs", make_envs_then_signal)
    run_dir = tmp_path / "run"
    out = train_recipe.train(compose_config(tiny(run_dir, "checkpoint_every=0")))
    assert out["stopped_by"] == "SIGTERM" and out["exit_code"] == 128 + signal.SIGTERM
    assert out["env_steps"] == 10  # the first episode's end
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"] == 10
