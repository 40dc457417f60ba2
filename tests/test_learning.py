"""A real learning run: single-task SAC on reach-v3 must reach success >= 0.9.

Nothing short of learning catches a sign or key error in the loss, the per-task α, the target
updates or the env wiring. The run is the fast single-task sanity preset of
``benchmarks/single_task.sh`` (``single_task_sanity_fast_mtsac``: MT-SAC 400x3, α from 0.1,
learning rates 1e-3, batch 128, the goal fixed by the seed, 150-step episodes, v2 reward) with a
fixed seed and one thread. It stops at the first evaluation with success >= 0.9
(``stop_at_success``), so it lasts as long as learning takes (≈3 minutes on 2 cores); the budget
is a ceiling with margin: the suite's five seeds (docs/results/single_task) first reached 0.9 at
4,500-6,000 steps, this one at 6,000.

With one fixed goal and a deterministic policy every evaluation is all or nothing (the policy
ends inside reach-v3's 5 cm success radius or not), so the untrained policy scores 0 and the
trained one 1.
"""

from __future__ import annotations

import csv

import pytest
from recipe_utils import compose_config, load_recipe

train_recipe = load_recipe("train")

# env steps per task: the ceiling, 2.5 times the slowest suite seed's first step at 0.9
BUDGET = 15_000
EVAL_EVERY = 1500


@pytest.mark.learning
def test_single_task_sac_solves_reach(tmp_path):
    run_dir = tmp_path / "run"
    cfg = compose_config(
        [
            "+experiment=single_task_sanity_fast_mtsac",
            "env.benchmark=[reach-v3]",
            "env.name=reach-v3",
            "seed=1",
            f"total_steps={BUDGET}",
            f"eval_every={EVAL_EVERY}",
            "stop_at_success=0.9",
            "checkpoint_every=0",
            "logger=csv",
            "progress=false",
            "threads=1",  # the suite's seed-1 run, step for step on the suite's machine
            f"run_dir={run_dir}",
        ]
    )
    out = train_recipe.train(cfg)
    scalars = run_dir / "csv" / cfg.run_name / "scalars"
    curve = read_curve(scalars / "eval" / "success_rate.csv")
    assert out["reached_stop_at_success"], f"reach-v3 did not reach 0.9 by {BUDGET}: {curve}"
    assert curve[0] == 0.0  # the untrained policy does not reach the goal
    assert max(curve.values()) >= 0.9 and curve[out["env_steps"]] >= 0.9
    # The policy starts near-uniform (≈2.5 nats), far above the entropy target (-4 nats for 4
    # action dims): α falls from its start (0.1), and the entropy falls toward the target.
    assert min(read_curve(scalars / "train" / "alpha.csv").values()) < 0.08
    assert min(read_curve(scalars / "train" / "entropy.csv").values()) < 0.0


def read_curve(path) -> dict[int, float]:
    with open(path) as f:
        return {int(float(step)): float(value) for step, value in csv.reader(f)}
