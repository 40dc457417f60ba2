"""A real learning run: single-task SAC on reach-v3 must reach success >= 0.9.

Nothing short of learning catches a sign or key error in the loss, the per-task α, the target
updates or the env wiring. The run is the single-task sanity preset of
``benchmarks/single_task.sh`` (MT-SAC 400x3, α from 0.1, batch 128, the goal fixed by the seed,
150-step episodes, v2 reward) with a fixed seed and one thread, step for step the suite's seed-2
run on the machine of docs/results/single_task (6 minutes there when the machine is free). It is
in the slow tier (``make test-all``): another CPU rounds differently and so follows another
trajectory, and one suite seed in three had not reached 0.9 by this budget.

With one fixed goal and a deterministic policy every evaluation is all or nothing: a policy that
stops just outside reach-v3's 5 cm success radius scores 0, one just inside scores 1, and a
learning policy can flip between the two from one evaluation to the next (seed 1 of the suite
did, between 6,000 and 12,000 steps). The test therefore asks for success >= 0.9 in one of the
last three evaluations, after an untrained policy that scores 0.
"""

from __future__ import annotations

import csv

import pytest
from recipe_utils import compose_config, load_recipe

train_recipe = load_recipe("train")

# env steps; suite seeds 1 and 2 first reach 0.9 at 6,000 and 7,500, seed 3 not by 12,000
BUDGET = 10_500
EVAL_EVERY = 1500


@pytest.mark.slow
@pytest.mark.learning
def test_single_task_sac_solves_reach(tmp_path):
    run_dir = tmp_path / "run"
    cfg = compose_config(
        [
            "+experiment=single_task_sanity_mtsac",
            "env.benchmark=[reach-v3]",
            "env.name=reach-v3",
            "seed=2",
            f"total_steps={BUDGET}",
            f"eval_every={EVAL_EVERY}",
            "checkpoint_every=0",
            "logger=csv",
            "progress=false",
            "threads=1",  # the suite's seed-2 run, step for step
            f"run_dir={run_dir}",
        ]
    )
    out = train_recipe.train(cfg)
    assert out["env_steps"] == BUDGET
    path = run_dir / "csv" / cfg.run_name / "scalars" / "eval" / "success_rate.csv"
    with open(path) as f:
        curve = {int(float(step)): float(value) for step, value in csv.reader(f)}
    assert sorted(curve) == list(range(0, BUDGET + 1, EVAL_EVERY))
    assert curve[0] == 0.0  # the untrained policy does not reach the goal
    last = [curve[s] for s in sorted(curve)[-3:]]
    assert max(last) >= 0.9, f"reach-v3 success over the last evaluations: {curve}"
    # the policy left its near-uniform start (≈2.5 nats) for the entropy target (-4 nats)
    assert out["train/entropy"] < 0.0
