"""The quickstart's config: what `make train` runs, checked, and its pipeline run for a few steps.

That the quickstart learns (two of its three tasks solved within five minutes on 2 cores) is
checked by ``benchmarks/quickstart.sh``, whose figures are in docs/results/quickstart.
"""

from __future__ import annotations

import re

from recipe_utils import ROOT, compose_config, load_recipe

from ptsl_torchrl.checkpoint import load_checkpoint
from ptsl_torchrl.config import validate_config
from ptsl_torchrl.envs import benchmark_task_names
from ptsl_torchrl.protocols import protocol_of

train_recipe = load_recipe("train")


def test_make_train_runs_the_quickstart_preset():
    makefile = (ROOT / "Makefile").read_text()
    target = re.search(r"^train:.*\n\t(.+)$", makefile, flags=re.M)
    assert target and "recipes/train.py +experiment=quickstart $(ARGS)" in target.group(1)


def test_quickstart_config_is_a_labelled_small_multi_task_set_that_fits_five_minutes():
    cfg = compose_config(["+experiment=quickstart"])
    names = validate_config(cfg)
    assert names == list(benchmark_task_names(list(cfg.env.benchmark)))
    assert len(names) >= 2 and all(name.endswith("-v3") for name in names)  # real Meta-World
    assert cfg.preset.startswith("quickstart") and cfg.env.name.startswith("quickstart")
    assert cfg.model.arch == "mtsac"
    # not a named protocol: the report labels it custom, with its settings
    assert protocol_of(cfg.env, cfg.eval_episodes).startswith("custom")
    # evaluation, logging and checkpoints are on; the last step is a checkpoint
    assert cfg.eval_every > 0 and cfg.total_steps % cfg.eval_every == 0
    assert cfg.checkpoint_every > 0 and cfg.total_steps % cfg.checkpoint_every == 0
    assert cfg.logger.backend == "wandb" and cfg.logger.mode == "offline"
    # five minutes on 2 cores, install not counted: the loop stops by then on a slower machine
    assert cfg.time_budget_s is not None and cfg.time_budget_s <= 270
    assert cfg.algo.sampler == "task_balanced" and cfg.algo.batch_size % len(names) == 0
    assert cfg.algo.init_random_steps < cfg.eval_every * 2


def test_quickstart_pipeline_runs_end_to_end_for_a_few_steps(tmp_path):
    run_dir = tmp_path / "run"
    cfg = compose_config(
        [
            "+experiment=quickstart",
            "total_steps=300",
            "eval_every=150",
            "checkpoint_every=150",
            "algo.init_random_steps=150",
            "logger.log_every=150",
            "progress=false",
            "threads=1",
            f"run_dir={run_dir}",
        ]
    )
    out = train_recipe.train(cfg)
    assert out["env_steps"] == 300 and out["updates"] == 150
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["env_steps"] == 300
    scalars = run_dir / "csv" / cfg.run_name / "scalars"
    for name in cfg.env.benchmark:  # per-task evaluation, logged
        assert (scalars / "eval" / "success_rate" / f"{name}.csv").is_file()
    assert (scalars / "train" / "alpha.csv").is_file()
    assert any((run_dir / "wandb").glob("offline-run-*"))
