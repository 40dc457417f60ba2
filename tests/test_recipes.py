from __future__ import annotations

import csv
import math

import pytest
import torch
from recipe_utils import compose_config, load_recipe

from ptsl_torchrl.config import ConfigError

train_recipe = load_recipe("train")

SMALL = "env.benchmark=[reach-v3,drawer-close-v3]"


def tiny(run_dir, *extra: str) -> list[str]:
    """A run of a few hundred frames with small networks and batches."""
    return [
        f"run_dir={run_dir}",
        "progress=false",
        "env.max_episode_steps=10",
        "total_steps=40",
        "eval_every=20",
        "checkpoint_every=20",
        "algo.init_random_steps=10",
        "algo.batch_size=20",
        "logger.log_every=10",
        "eval_episodes=2",
        "threads=1",
        *extra,
    ]


def small_mtsac(run_dir, *extra):
    """A tiny MT-SAC run with CSV logging only."""
    return compose_config(
        [SMALL, "model=mtsac", "model.hidden_dim=16", "logger=csv", *tiny(run_dir), *extra]
    )


def read_csv(path):
    with open(path) as f:
        return [(int(float(step)), float(value)) for step, value in csv.reader(f)]


def test_tiny_end_to_end_on_mt10(tmp_path):
    run_dir = tmp_path / "run"
    cfg = compose_config(
        [
            "+experiment=care_ptsl_mt10_paper",
            "logger=wandb",
            "model.hidden_dim=64",
            "model.ptsl_dim=8",
            *tiny(run_dir),
        ]
    )
    out = train_recipe.train(cfg)
    assert out["env_steps"] == 40
    assert out["updates"] == 30  # one update per vector-env step after the 10 random ones
    for key in ("train/loss_actor", "train/loss_qvalue", "train/loss_alpha"):
        assert math.isfinite(out[key])
    scalars = next((run_dir / "csv").iterdir()) / "scalars"
    success = read_csv(scalars / "eval" / "success_rate.csv")
    assert [s for s, _ in success] == [0, 20, 40]
    assert all(0.0 <= v <= 1.0 for _, v in success)
    assert (scalars / "eval" / "success_rate" / "reach-v3.csv").is_file()
    assert (scalars / "eval" / "return" / "window-close-v3.csv").is_file()
    assert read_csv(scalars / "train" / "loss_qvalue.csv")
    # train/frames once per logged step, eval steps included
    frame_steps = [s for s, _ in read_csv(scalars / "train" / "frames.csv")]
    assert frame_steps == sorted(set(frame_steps))
    assert (run_dir / "checkpoint.pt").is_file()
    # The offline wandb run was written next to the CSV log.
    wandb_runs = list((run_dir / "wandb").glob("offline-run-*"))
    assert len(wandb_runs) == 1
    assert list(wandb_runs[0].glob("run-*.wandb"))


def test_kill_and_resume_gives_the_same_parameters(tmp_path):
    """A run halted right after its step-20 checkpoint and resumed to step 40 ends with exactly
    the parameters (actor, both critics, target critics, log-alpha) of an uninterrupted 40-step
    run with the same seed; the resumed run continues the same goal schedule, replay buffer,
    optimizer states and RNG streams."""
    common = [SMALL, "model=mtsac", "model.hidden_dim=32", "logger=csv", "seed=3"]
    straight = train_recipe.train(compose_config([*common, *tiny(tmp_path / "a")]))

    halted = train_recipe.train(
        compose_config([*common, *tiny(tmp_path / "b")]), halt_after_step=20
    )
    assert halted["env_steps"] == 20
    resumed = train_recipe.train(compose_config([*common, *tiny(tmp_path / "b"), "resume=true"]))
    assert resumed["env_steps"] == 40
    assert resumed["updates"] == straight["updates"]

    expected = straight["loss"].state_dict()
    got = resumed["loss"].state_dict()
    assert expected.keys() == got.keys()
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0, msg=key)


def test_existing_run_is_not_overwritten(tmp_path):
    cfg = small_mtsac(tmp_path / "r", "total_steps=20")
    train_recipe.train(cfg)
    before = (tmp_path / "r" / "checkpoint.pt").read_bytes()
    with pytest.raises(ConfigError, match="resume=true"):
        train_recipe.train(cfg)
    assert (tmp_path / "r" / "checkpoint.pt").read_bytes() == before


def test_non_finite_loss_stops_and_keeps_checkpoint(tmp_path, monkeypatch):
    cfg = small_mtsac(tmp_path / "r")
    real = train_recipe.make_sac_update

    def poisoned(*args, **kwargs):
        update = real(*args, **kwargs)
        calls = {"n": 0}

        def step(batch):
            out = update(batch)
            calls["n"] += 1
            if calls["n"] > 15:  # after the step-20 checkpoint
                out["loss_qvalue"] = torch.tensor(float("nan"))
            return out

        step.compile_seconds = None  # an eager update: no compile cost to log
        return step

    monkeypatch.setattr(train_recipe, "make_sac_update", poisoned)
    with pytest.raises(train_recipe.NonFiniteLossError, match="non-finite"):
        train_recipe.train(cfg)
    from ptsl_torchrl.checkpoint import load_checkpoint

    state = load_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert state["counters"]["env_steps"] == 20


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("model=nope", "nope"),
        ("model.arch=transformer", "model.arch"),
        ("+model.hiden_dim=3", "hiden_dim"),
        ("env.benchmark=MT7", "MT7"),
        ("model.ptsl_dim=400", "smaller than"),
        ("algo.batch_size=1281", "divisible"),
        ("total_steps=0", "total_steps"),
        ("algo.init_random_steps=-1", "init_random_steps"),
        ("checkpoint_every=15", "episode"),
        ("model.task_embeddings_path=/no/such/file.json", "no such file"),
        ("env.goals=random", "resample"),
        ("algo.compile_warmup=-1", "compile_warmup"),
        ("algo.compile_warmup=true", "compile_warmup"),
        ("algo.cudagraphs=yes", "algo.cudagraphs"),
        pytest.param(
            "algo.cudagraphs=true",
            "needs device=cuda",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="device=cpu is the default"),
        ),
    ],
)
def test_invalid_override_raises_with_message(tmp_path, override, match, monkeypatch):
    import ptsl_torchrl.envs.metaworld as mw

    monkeypatch.setattr(mw, "_cached_tasks", lambda *a: pytest.fail("env built"))
    try:
        cfg = compose_config([*tiny(tmp_path / "r"), override])
    except Exception as err:  # Hydra rejects unknown groups and keys itself
        assert match in str(err)
        return
    with pytest.raises(ConfigError, match=match):
        train_recipe.train(cfg)


def test_evaluate_recipe_on_a_saved_checkpoint(tmp_path, capsys):
    import json

    evaluate_recipe = load_recipe("evaluate")
    run_dir = tmp_path / "r"
    cfg = small_mtsac(run_dir, "total_steps=20")
    train_recipe.train(cfg)
    assert evaluate_recipe.main([str(run_dir), "--episodes", "2"]) == 0
    out = json.loads((run_dir / "eval_mwplus.json").read_text())
    assert out["episodes_per_task"] == 2
    assert set(out["success"]) == {"reach-v3", "drawer-close-v3"}
    assert "mean" in capsys.readouterr().out
    assert evaluate_recipe.main([str(tmp_path / "missing")]) == 2


def test_time_budget_stops_at_an_episode_end_with_a_last_evaluation_and_checkpoint(tmp_path):
    from ptsl_torchrl.checkpoint import load_checkpoint

    run_dir = tmp_path / "r"
    cfg = small_mtsac(run_dir, "total_steps=400", "time_budget_s=0.001")
    out = train_recipe.train(cfg)
    assert out["env_steps"] == 10  # the first episode boundary (10-step episodes)
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"] == 10
    scalars = next((run_dir / "csv").iterdir()) / "scalars"
    steps = [s for s, _ in read_csv(scalars / "eval" / "success_rate.csv")]
    assert steps[0] == 0 and steps[-1] == out["env_steps"]


def test_stop_at_success_ends_the_run_after_that_evaluation_with_a_checkpoint(
    tmp_path, monkeypatch
):
    from ptsl_torchrl.checkpoint import load_checkpoint

    real_evaluate, calls = train_recipe.evaluate, []

    def evaluate(*args, **kwargs):  # the third evaluation (env step 40) scores 1
        out = real_evaluate(*args, **kwargs)
        calls.append(out["success_rate"])
        return {**out, "success_rate": 1.0} if len(calls) == 3 else out

    monkeypatch.setattr(train_recipe, "evaluate", evaluate)
    run_dir = tmp_path / "r"
    cfg = small_mtsac(
        run_dir, "total_steps=100", "eval_every=20", "checkpoint_every=30", "stop_at_success=0.9"
    )
    out = train_recipe.train(cfg)
    assert out["env_steps"] == 40 and out["reached_stop_at_success"]
    assert out["eval/success_rate"] == 1.0
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"] == 40
    scalars = next((run_dir / "csv").iterdir()) / "scalars"
    assert [s for s, _ in read_csv(scalars / "eval" / "success_rate.csv")] == [0, 20, 40]


@pytest.mark.slow  # compiles the update
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_compiled_run_logs_its_compile_time(tmp_path, capsys):
    torch.compiler.reset()
    run_dir = tmp_path / "run"
    cfg = small_mtsac(run_dir, "algo.compile=true", "algo.compile_warmup=2", "eval_every=0")
    out = train_recipe.train(cfg)
    assert out["updates"] == 30 and math.isfinite(out["train/loss_qvalue"])
    assert out["time/compile_s"] > 0
    assert "compiled update ready" in capsys.readouterr().out
    scalars = next((run_dir / "csv").iterdir()) / "scalars"
    # logged once, at the step of the first compiled update (random phase 10, 2 eager updates)
    assert [s for s, _ in read_csv(scalars / "time" / "compile_s.csv")] == [13]
