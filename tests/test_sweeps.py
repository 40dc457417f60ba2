"""Sweeps (``recipes/train.py -m``): naming of the jobs' run dirs, ``resume=auto``, and real
sweeps with Hydra's basic launcher, submitit (local, and SLURM's rendered sbatch script) and
Ray (``scripts/ray_sweep.py``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from recipe_utils import CONFIGS, ROOT, compose_config, load_recipe
from test_faults import _assert_equal_nested, _assert_same_state, _train_cli, _wait_for, tiny

from ptsl_torchrl.checkpoint import load_checkpoint
from ptsl_torchrl.config import ConfigError, validate_config
from ptsl_torchrl.sweeps import requeue_after_stop, sweep_job_overrides

train_recipe = load_recipe("train")
report_recipe = load_recipe("report")

EXPERIMENTS = sorted(p.stem for p in (CONFIGS / "experiment").glob("*.yaml"))


def compose_job(overrides: list[str]) -> tuple:
    """A job's config as Hydra builds it in a multirun, and the sweep dir Hydra makes."""
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return _compose_job(overrides)


def _compose_job(overrides: list[str]) -> tuple:
    cfg = compose("config", [*overrides, "hydra.mode=MULTIRUN"], return_hydra_config=True)
    return cfg, cfg.hydra.sweep.dir


def sweep_args(*extra: str) -> list[str]:
    """The tiny run of tests/test_faults.py, without its run_dir (a sweep places it)."""
    return [a for a in tiny(Path("unused"), *extra) if not a.startswith("run_dir=")]


# ---- naming and config (fast)
def test_a_single_run_keeps_runs_run_name_and_refuses_an_existing_dir():
    cfg = compose_config(["+experiment=care_ptsl_mt10_mwplus", "seed=3"])
    assert cfg.run_dir == "runs/care_ptsl_mt10_mwplus__mt10__s3"
    assert cfg.resume is False
    assert cfg.sweep_name is None and cfg.sweep_dir is None and cfg.logger.group is None
    validate_config(cfg)


def test_a_sweep_job_writes_into_the_sweep_folder_grouped_by_the_sweep():
    cfg, sweep_dir = compose_job(["+experiment=care_ptsl_mt10_mwplus", "seed=3", "sweep_name=s"])
    assert sweep_dir == "sweeps/s"
    assert cfg.run_dir == "sweeps/s/care_ptsl_mt10_mwplus__mt10__s3"
    assert cfg.logger.group == "s" and cfg.resume == "auto"
    assert cfg.hydra.sweep.subdir == "."  # Hydra makes no folder of its own per job
    # The default name is the launch time, the same for every job of the sweep.
    cfg, _ = compose_job([])
    assert len(cfg.sweep_name) == len("2026-01-31_12-00-00")
    assert cfg.run_dir == f"sweeps/{cfg.sweep_name}/{cfg.run_name}"
    # One place moves the whole sweep (Hydra's sweep dir follows).
    cfg, sweep_dir = compose_job(["sweep_name=s", "sweep_dir=/scratch/x"])
    assert sweep_dir == "/scratch/x" and cfg.run_dir.startswith("/scratch/x/")


def test_every_preset_and_seed_gets_its_own_run_dir():
    """<preset>__<env.name>__s<seed>: env.name says the benchmark and the protocol, so every
    preset (all of configs/experiment) and seed of a sweep has its own run dir."""
    runs = {}
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        for experiment in EXPERIMENTS:
            cfg, _ = _compose_job([f"+experiment={experiment}", "sweep_name=s"])
            runs[experiment] = (cfg.preset, cfg.env.name)
            benchmark, protocol = cfg.env.benchmark, cfg.env.protocol
            if isinstance(benchmark, str):
                assert cfg.env.name == benchmark.lower() + ("_paper" if protocol == "paper" else "")
            else:  # a task list (the single-task presets): its env config names it
                assert cfg.env.name
            assert cfg.run_dir == f"sweeps/s/{cfg.preset}__{cfg.env.name}__s1"
        for seed in (2, 3):
            cfg, _ = _compose_job([f"+experiment={EXPERIMENTS[0]}", f"seed={seed}", "sweep_name=s"])
            assert cfg.run_dir == "sweeps/s/{}__{}__s{}".format(*runs[EXPERIMENTS[0]], seed)
    assert len(set(runs.values())) == len(runs)


def test_sweep_job_overrides_match_a_multirun_job():
    """scripts/ray_sweep.py starts each job as a single run with these overrides."""
    job = ["+experiment=mtsac_matched_mt10_mwplus", "seed=2"]
    multirun, _ = compose_job([*job, "sweep_name=s"])
    single = compose_config([*job, *sweep_job_overrides("s", "sweeps/s")])
    for key in ("run_dir", "sweep_name", "sweep_dir", "resume", "run_name"):
        assert single[key] == multirun[key], key
    assert single.logger.group == multirun.logger.group == "s"


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("sweep_name=a/b", "sweep_name must not contain '/'"),
        ("resume=''", "resume must be true, false, auto or a checkpoint path"),
        ("sweep_dir=''", "sweep_dir must be a non-empty string"),
    ],
)
def test_bad_sweep_values_are_refused(override, match):
    with pytest.raises(ConfigError, match=match):
        validate_config(compose_config([override]))


def test_slurm_and_local_launcher_configs():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")  # the `sweeps` extra
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        slurm, _ = _compose_job(["hydra/launcher=submitit_slurm", "hydra.launcher.partition=gpu"])
        local, _ = _compose_job(["hydra/launcher=submitit_local"])
    slurm, local = slurm.hydra.launcher, local.hydra.launcher
    assert slurm._target_.endswith("SlurmLauncher") and local._target_.endswith("LocalLauncher")
    assert slurm.partition == "gpu" and slurm.gpus_per_node == 1 and slurm.signal_delay_s > 0
    assert slurm.max_num_timeout > 0
    assert slurm.submitit_folder.startswith(slurm.submitit_folder.split("/.submitit")[0])


# ---- resume=auto (fast: tiny runs)
def test_resume_auto_starts_then_continues_exactly_and_a_finished_run_is_left_alone(
    tmp_path, capsys
):
    run_dir = tmp_path / "run"
    extra = ("seed=6", "resume=auto")
    train_recipe.train(compose_config(tiny(run_dir, *extra)), halt_after_step=20)  # a new run
    resumed = train_recipe.train(compose_config(tiny(run_dir, *extra)))  # its checkpoint
    straight = train_recipe.train(compose_config(tiny(tmp_path / "straight", "seed=6")))
    assert resumed["updates"] == straight["updates"]
    _assert_same_state(straight["loss"], resumed["loss"])
    # A re-launched sweep: the finished run does nothing and says so (exit code 0).
    before = (run_dir / "checkpoint.pt").read_bytes()
    train_recipe.main(compose_config(tiny(run_dir, *extra)))
    assert "nothing to do: the run in" in capsys.readouterr().out
    assert (run_dir / "checkpoint.pt").read_bytes() == before
    # resume=true keeps refusing a finished run.
    with pytest.raises(ConfigError, match="already reached total_steps"):
        train_recipe.train(compose_config(tiny(run_dir, "seed=6", "resume=true")))


def test_resume_auto_never_overwrites_a_run_without_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run_meta.json").write_text("{}")
    with pytest.raises(ConfigError, match="already exists"):
        train_recipe.train(compose_config(tiny(run_dir, "resume=auto")))
    assert [p.name for p in run_dir.iterdir()] == ["run_meta.json"]


def test_requeue_after_stop_does_nothing_outside_a_submitit_job(monkeypatch):
    monkeypatch.delenv("SUBMITIT_FOLDER", raising=False)
    requeue_after_stop("SIGUSR2")  # returns: nothing to requeue


# ---- real sweeps
def _cli(args: list[str], cwd: Path, timeout: float = 600, **kwargs) -> subprocess.CompletedProcess:
    proc = _train_cli(args, cwd, **kwargs)
    out, err = proc.communicate(timeout=timeout)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _assert_finished(run_dir: Path, steps: int = 40) -> None:
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"] == steps
    assert {p.name for p in run_dir.iterdir()} == {
        "checkpoint.pt",
        "config.yaml",
        "csv",
        "run_meta.json",
    }  # no .hydra/ or log file of Hydra's in a run dir


def test_local_multirun_writes_one_sweep_folder_and_one_report(tmp_path):
    """Two methods of a sweep with Hydra's basic launcher, then one report over the sweep."""
    methods = [a for a in sweep_args() if not a.startswith("model=")] + ["model=mtsac,mtmhsac"]
    args = ["-m", "sweep_name=two", *methods]
    done = _cli(args, tmp_path)
    assert done.returncode == 0, done.stderr
    sweep = tmp_path / "sweeps" / "two"
    runs = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert runs == ["mtmhsac__mt10__s1", "mtsac__mt10__s1"]
    for run in runs:
        _assert_finished(sweep / run)
        config = (sweep / run / "config.yaml").read_text()
        assert "group: two" in config and "resume: auto" in config
    assert report_recipe.main([str(sweep), "--out", str(tmp_path / "report")]) == 0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "mtsac" in report and "mtmhsac" in report
    # The same command again continues the sweep: both runs are finished, nothing is changed.
    before = {run: (sweep / run / "checkpoint.pt").read_bytes() for run in runs}
    again = _cli(args, tmp_path)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count("nothing to do") == 2
    assert before == {run: (sweep / run / "checkpoint.pt").read_bytes() for run in runs}


def test_submitit_local_sweep_of_two_jobs(tmp_path):
    args = ["-m", "hydra/launcher=submitit_local", "sweep_name=sub", *sweep_args(), "seed=1,2"]
    done = _cli(args, tmp_path)
    assert done.returncode == 0, done.stderr
    sweep = tmp_path / "sweeps" / "sub"
    for seed in (1, 2):
        _assert_finished(sweep / f"mtsac__mt10__s{seed}")
    assert len(list((sweep / ".submitit").glob("*/*_result.pkl"))) == 2


def _submitit_task(cwd: Path, timeout: float = 120) -> int:
    """The pid of the process that runs a submitit job started from ``cwd``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for proc in Path("/proc").iterdir():
            try:
                cmd = (proc / "cmdline").read_bytes().split(b"\0")
                if b"submitit.core._submit" in cmd and os.readlink(proc / "cwd") == str(cwd):
                    return int(proc.name)
            except (OSError, ValueError):
                continue
        time.sleep(0.1)
    raise AssertionError("no submitit job process found")


@pytest.mark.slow  # about a minute: a run of 300 steps, twice
def test_submitit_requeue_after_sigusr2_continues_bit_identically(tmp_path):
    """SIGUSR2 (what SLURM sends before the time limit) to a submitit job: the run finishes its
    episode and checkpoints, submitit's handler requeues the job, and the requeued job resumes;
    the final state equals an uninterrupted run's bit for bit."""
    extra = ("seed=5", "total_steps=300", "checkpoint_every=20", "eval_every=0")
    args = ["-m", "hydra/launcher=submitit_local", "sweep_name=rq", *sweep_args(*extra)]
    proc = _train_cli(args, tmp_path)
    run_dir = tmp_path / "sweeps" / "rq" / "mtsac__mt10__s5"
    _wait_for(run_dir / "checkpoint.pt", proc)  # in the training loop, past step 20
    os.kill(_submitit_task(tmp_path), signal.SIGUSR2)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    (job,) = (tmp_path / "sweeps" / "rq" / ".submitit").glob("*/*_0_log.err")
    err, out = job.read_text(), job.with_suffix(".out").read_text()
    assert "SIGUSR2 received" in err and "stopped by SIGUSR2" in err  # our checkpoint, then
    assert "Calling checkpoint method" in out and "Requeued job" in out  # submitit's requeue
    assert out.count("Starting with JobEnvironment") == 2  # the job ran twice
    stopped_at = int(err.split("stopped by SIGUSR2 at env step ")[1].split(":")[0])
    assert 20 < stopped_at < 300 and stopped_at % 10 == 0  # at an episode's end, mid-run
    resumed = load_checkpoint(run_dir / "checkpoint.pt")
    assert resumed["counters"]["env_steps"] == 300

    straight = train_recipe.train(compose_config(tiny(tmp_path / "straight", *extra)))
    assert resumed["counters"]["updates"] == straight["updates"]
    expected = straight["loss"].state_dict()
    assert resumed["loss"].keys() == expected.keys()
    for key, value in expected.items():
        torch.testing.assert_close(resumed["loss"][key], value, rtol=0, atol=0, msg=key)
    reference = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    _assert_equal_nested(resumed["optimizers"], reference["optimizers"])


def test_slurm_sbatch_script_is_rendered_with_the_launcher_config(tmp_path):
    """A dry submission: a fake sbatch on PATH keeps the script submitit renders, then fails
    (no cluster here), before any job runs."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    kept = tmp_path / "sbatch_script.sh"
    sbatch = bin_dir / "sbatch"
    sbatch.write_text(f'#!/bin/sh\nfor a; do last="$a"; done\ncp "$last" {kept}\nexit 1\n')
    sbatch.chmod(0o755)
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit looks for srun first
    (bin_dir / "srun").chmod(0o755)
    args = [
        "-m",
        "hydra/launcher=submitit_slurm",
        "hydra.launcher.partition=gpu",
        "hydra.launcher.gpus_per_node=2",
        "hydra.launcher.cpus_per_task=6",
        "hydra.launcher.mem_gb=32",
        "hydra.launcher.timeout_min=90",
        "sweep_name=slurm",
        "device=cpu",
        "seed=1,2,3",
    ]
    env = {"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    done = _cli(args, tmp_path, env=env)
    assert done.returncode != 0 and kept.is_file(), done.stderr
    script = kept.read_text()
    for line in (
        "#SBATCH --partition=gpu",
        "#SBATCH --gpus-per-node=2",
        "#SBATCH --cpus-per-task=6",
        "#SBATCH --mem=32GB",
        "#SBATCH --time=90",
        "#SBATCH --signal=USR2@300",
        "#SBATCH --array=0-2%3",  # min(jobs, array_parallelism)
        "#SBATCH --job-name=ptsl_train",
        "#SBATCH --open-mode=append",
    ):
        assert line in script.splitlines(), (line, script)
    assert "-m submitit.core._submit" in script
    assert str(tmp_path / "sweeps" / "slurm" / ".submitit") in script
    assert not list((tmp_path / "sweeps" / "slurm").glob("*__s*"))  # no job ran


def test_ray_sweep_of_two_jobs_on_a_local_ray_instance(tmp_path):
    args = ["--address", "local", "--local-cpus", "2", "--sweep-name", "ray"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "WANDB_MODE": "offline"}
    script = str(ROOT / "scripts" / "ray_sweep.py")
    done = subprocess.run(
        [sys.executable, script, *args, "--", *sweep_args(), "seed=1,2"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    sweep = tmp_path / "sweeps" / "ray"
    for seed in (1, 2):
        _assert_finished(sweep / f"mtsac__mt10__s{seed}")
        config = (sweep / f"mtsac__mt10__s{seed}" / "config.yaml").read_text()
        assert "group: ray" in config and "resume: auto" in config
    assert done.stdout.count("exit code 0") == 2
