from __future__ import annotations

import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from ptsl_torchrl.analysis import (
    ALPHA_METRIC,
    ELAPSED_METRIC,
    ENTROPY_METRIC,
    PER_TASK_SUCCESS_PREFIX,
    PROTOCOL_LABELS,
    SUCCESS_METRIC,
    ReportError,
    Series,
    aggregate_estimates,
    build_report,
    find_run_dirs,
    format_duration,
    group_runs,
    interquartile_mean,
    load_run,
    load_runs,
    performance_profiles,
    probability_of_improvement,
    read_csv_scalars,
    standard_error,
    write_report,
)

REPO = Path(__file__).resolve().parent.parent
TASKS = ("reach", "push", "pick-place", "door-open")


def _write_meta(run_dir: Path, **meta) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run_meta.json").write_text(json.dumps(meta))


def make_run(
    root: Path,
    *,
    method: str,
    seed: int,
    success: dict[int, float],
    task_success: dict[str, dict[int, float]] | None = None,
    protocol: str = "paper",
    benchmark: str = "MT10",
    tasks: tuple[str, ...] = TASKS,
    extra: dict[str, dict[int, float]] | None = None,
) -> Path:
    """Writes a run directory by hand, in the layout TorchRL's CSVLogger produces.

    ``extra`` holds further metrics to log (``train/alpha``, ``time/elapsed_s``, ...).
    """
    name = f"{method}__{benchmark}__{protocol}__s{seed}"
    run_dir = root / name
    _write_meta(
        run_dir,
        run_name=name,
        method=method,
        benchmark=benchmark,
        protocol=protocol,
        seed=seed,
        task_names=list(tasks),
        commit="abc1234",
        command=f"python recipes/train.py seed={seed} | tee log.txt",
        machine="test-box",
    )
    scalars = run_dir / "csv" / name / "scalars"
    metrics = {SUCCESS_METRIC: success}
    for task, values in (task_success or {}).items():
        metrics[PER_TASK_SUCCESS_PREFIX + task] = values
    metrics.update(extra or {})
    for metric, values in metrics.items():
        path = scalars / f"{metric}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{s},{v}\n" for s, v in values.items()))
    return run_dir


def make_task_run(root: Path, *, method: str, seed: int, table: dict[int, list[float]], **kw):
    """A run whose mean success at each step is the mean of its per-task values."""
    task_success = {t: {s: vals[i] for s, vals in table.items()} for i, t in enumerate(TASKS)}
    success = {s: float(np.mean(vals)) for s, vals in table.items()}
    return make_run(
        root, method=method, seed=seed, success=success, task_success=task_success, **kw
    )


# Per-seed, per-task success of method "care_ptsl" at steps 0 and 60000 (last).
A_FINAL = {
    0: [1.0, 1.0, 0.0, 0.0],
    1: [1.0, 0.0, 1.0, 0.0],
    2: [1.0, 1.0, 1.0, 0.0],
}


@pytest.fixture
def runs_root(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    # care_ptsl's seeds sit in a sweep folder, a few levels down.
    for seed, final in A_FINAL.items():
        make_task_run(
            root / "sweep" / "2026-01-01" / str(seed),
            method="care_ptsl",
            seed=seed,
            table={0: [0.0] * 4, 30000: [0.0, 0.0, 1.0, 0.0], 60000: final},
        )
    # mtsac logs only the mean success, at slightly different eval steps per seed.
    make_run(root, method="mtsac", seed=0, success={0: 0.1, 30000: 0.2, 60000: 0.4})
    make_run(root, method="mtsac", seed=1, success={0: 0.0, 30000: 0.3, 59990: 0.5})
    make_run(
        root / "mwplus",
        method="care_ptsl",
        seed=0,
        protocol="mwplus",
        success={0: 0.0, 30000: 0.25},
    )
    return root


# --------------------------------------------------------------------- reading


def test_csv_reader_matches_torchrl_csvlogger(tmp_path: Path):
    from torchrl.record.loggers.csv import CSVLogger

    run_dir = tmp_path / "run"
    logger = CSVLogger(exp_name="r0", log_dir=str(run_dir / "csv"))
    for step, value in [(0, 0.0), (100, 0.5), (200, 0.75)]:
        logger.log_scalar(SUCCESS_METRIC, value, step=step)
        for i, task in enumerate(TASKS):
            logger.log_scalar(PER_TASK_SUCCESS_PREFIX + task, float(i % 2), step=step)
    logger.log_scalar("time/sps", 12.5, step=200)
    _write_meta(
        run_dir,
        run_name="r0",
        method="m",
        benchmark="MT10",
        protocol="paper",
        seed=3,
        task_names=list(TASKS),
    )

    scalars = read_csv_scalars(run_dir / "csv" / "r0" / "scalars")
    expected = {SUCCESS_METRIC, "time/sps", *(PER_TASK_SUCCESS_PREFIX + t for t in TASKS)}
    assert set(scalars) == expected
    np.testing.assert_array_equal(scalars[SUCCESS_METRIC].steps, [0, 100, 200])
    np.testing.assert_array_equal(scalars[SUCCESS_METRIC].values, [0.0, 0.5, 0.75])

    run = load_run(run_dir)
    assert run.meta.seed == 3 and run.meta.commit == "unknown" and run.config is None
    assert list(run.task_success) == list(TASKS)
    assert run.task_success["push"].exactly_at(100) == 1.0
    (run_dir / "config.yaml").write_text(_config_yaml(PAPER_ENV))
    assert load_run(run_dir).config == run_dir / "config.yaml"
    (run_dir / "config.yaml").write_text("seed: 3\n")
    with pytest.raises(ReportError, match="cannot read the run's env settings"):
        load_run(run_dir)


PAPER_ENV = {
    "protocol": "paper",
    "goals": "fixed",
    "max_episode_steps": 150,
    "reward_function_version": "v1",
    "normalize_reward": True,
}
MWPLUS_ENV = {
    "protocol": "mwplus",
    "goals": "resample",
    "max_episode_steps": 500,
    "reward_function_version": "v2",
    "normalize_reward": False,
}


def _config_yaml(env: dict, eval_episodes: int | None = None) -> str:
    lines = [f"eval_episodes: {'null' if eval_episodes is None else eval_episodes}", "env:"]
    lines += [f"  {k}: {str(v).lower() if isinstance(v, bool) else v}" for k, v in env.items()]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "env, eval_episodes, expected",
    [
        (PAPER_ENV, None, "paper"),
        (PAPER_ENV, 1, "paper"),
        (MWPLUS_ENV, None, "mwplus"),
        (MWPLUS_ENV, 50, "mwplus"),
        # env=mt10_paper with v2, unnormalised rewards: not the paper protocol
        (
            PAPER_ENV | {"reward_function_version": "v2", "normalize_reward": False},
            None,
            "custom: fixed goals, 150 steps, v2 reward, 1 eval episode per task on the training "
            "goals",
        ),
        (
            MWPLUS_ENV,
            10,
            "custom: resample goals, 500 steps, v2 reward, 10 eval episodes per task on the "
            "first 10 of the 50 goals",
        ),
        (
            MWPLUS_ENV,
            100,
            "custom: resample goals, 500 steps, v2 reward, 100 eval episodes per task on all 50 "
            "goals in turn",
        ),
        (
            PAPER_ENV | {"max_episode_steps": 500},
            None,
            "custom: fixed goals, 500 steps, v1 reward, normalised, 1 eval episode per task on "
            "the training goals",
        ),
    ],
)
def test_protocol_is_derived_from_the_settings_used(
    tmp_path: Path, env: dict, eval_episodes, expected: str
):
    from ptsl_torchrl.protocols import protocol_label, protocol_of

    assert protocol_of(env, eval_episodes) == expected
    label = protocol_label(expected)
    if expected in PROTOCOL_LABELS:
        assert label == PROTOCOL_LABELS[expected]
    else:
        assert label == f"custom protocol ({expected.removeprefix('custom: ')})"
    # The report takes the run's config over what its run_meta.json claims.
    run = make_run(tmp_path, method="m", seed=0, success={0: 0.0}, protocol="paper")
    (run / "config.yaml").write_text(_config_yaml(env, eval_episodes))
    loaded = load_run(run)
    assert loaded.meta.protocol == expected and loaded.meta.protocol_label == label


def test_report_labels_a_mislabelled_paper_run_as_custom(tmp_path: Path):
    root = tmp_path / "runs"
    v2 = PAPER_ENV | {"reward_function_version": "v2", "normalize_reward": False}
    for seed in (0, 1):
        run = make_run(root, method="m", seed=seed, success={0: 0.0, 10: 0.5})
        (run / "config.yaml").write_text(_config_yaml(v2))
    paths = write_report(
        [root], tmp_path / "out", steps=[None], command="c", report_commit="x", num_resamples=50
    )
    md = paths["markdown"].read_text()
    assert PROTOCOL_LABELS["paper"] not in md
    assert "custom protocol (fixed goals, 150 steps, v2 reward, 1 eval episode" in md


def test_series_keeps_last_value_of_a_repeated_step_and_sorts():
    s = Series.from_pairs([(10, 1.0), (0, 0.0), (10, 2.0)])
    np.testing.assert_array_equal(s.steps, [0, 10])
    np.testing.assert_array_equal(s.values, [0.0, 2.0])


def test_nearest_step_at_or_before():
    s = Series.from_pairs([(0, 0.0), (30000, 0.3), (59990, 0.6)])
    assert s.at_or_before(60000) == (59990, 0.6)
    assert s.at_or_before(30000) == (30000, 0.3)
    assert s.at_or_before(29999) == (0, 0.0)
    assert Series.from_pairs([(10, 1.0)]).at_or_before(5) is None
    assert s.exactly_at(30000) == 0.3 and s.exactly_at(30001) is None


def test_run_dirs_are_found_at_any_depth(runs_root: Path):
    found = find_run_dirs([runs_root])
    assert len(found) == 6
    depths = sorted(len(d.relative_to(runs_root.resolve()).parts) for d in found)
    assert depths == [1, 1, 2, 4, 4, 4]
    # A run directory itself is a root too, and overlapping roots are de-duplicated.
    assert find_run_dirs([found[0], runs_root]) == found


# ------------------------------------------------------------------ statistics


def test_standard_error_uses_ddof_1():
    assert standard_error([0.2, 0.4, 0.9]) == pytest.approx(
        np.std([0.2, 0.4, 0.9], ddof=1) / 3**0.5
    )
    assert standard_error([1.0, 0.0]) == pytest.approx(0.5)  # std = 1/sqrt(2), / sqrt(2)
    assert math.isnan(standard_error([0.3]))


def test_iqm_is_the_hand_computed_trimmed_mean():
    # 8 scores: drop the 2 lowest and the 2 highest, mean of (3, 4, 5, 6).
    assert interquartile_mean([8, 1, 7, 2, 6, 3, 5, 4]) == pytest.approx(4.5)
    # 6 scores: floor(6/4) = 1 dropped at each end.
    assert interquartile_mean([0.0, 0.0, 0.5, 1.0, 1.0, 1.0]) == pytest.approx(2.5 / 4)
    # Fewer than 4 scores: the plain mean.
    assert interquartile_mean([0.2, 0.4, 0.9]) == pytest.approx(0.5)
    # A (runs, tasks) matrix is pooled: 3 runs x 4 tasks, 3 dropped at each end.
    scores = np.array([[0.9, 0.1, 0.5, 0.3], [1.0, 0.0, 0.6, 0.2], [0.8, 0.7, 0.4, 0.35]])
    middle = np.sort(scores.ravel())[3:9]
    assert interquartile_mean(scores) == pytest.approx(middle.mean())
    est = aggregate_estimates({"m": scores}, num_resamples=200)["m"]
    assert est.iqm == pytest.approx(middle.mean())
    assert est.mean == pytest.approx(scores.mean())


def test_bootstrap_cis_contain_the_estimates_and_are_reproducible():
    scores = np.random.default_rng(1).uniform(size=(5, 4))  # [seeds, tasks]
    np.random.seed(123)
    outside = np.random.get_state()[1].copy()
    a = aggregate_estimates({"a": scores, "b": scores * 0.5}, num_resamples=500, seed=7)
    # rliable draws from NumPy's global generator: it is seeded for the call, then restored.
    np.testing.assert_array_equal(np.random.get_state()[1], outside)
    for est in a.values():
        assert est.iqm_ci[0] < est.iqm < est.iqm_ci[1]
        assert est.mean_ci[0] < est.mean < est.mean_ci[1]
    # The same seed gives the same intervals, whatever other matrices are in the call.
    assert aggregate_estimates({"a": scores}, num_resamples=500, seed=7)["a"] == a["a"]
    assert aggregate_estimates({"a": scores}, num_resamples=500, seed=8)["a"] != a["a"]
    # Identical runs: resampling runs cannot move the aggregates.
    same = aggregate_estimates({"s": np.tile([[0.0, 0.5, 1.0, 1.0]], (3, 1))}, num_resamples=100)
    assert same["s"].iqm_ci == pytest.approx((0.75, 0.75))
    assert same["s"].mean_ci == pytest.approx((0.625, 0.625))
    with pytest.raises(ReportError, match="confidence"):
        aggregate_estimates({"a": scores}, confidence=95)


def test_probability_of_improvement():
    rng = np.random.default_rng(0)
    low = rng.uniform(0.0, 0.4, size=(3, 4))
    high = rng.uniform(0.6, 1.0, size=(5, 4))
    # Every run of `high` beats every run of `low` on every task.
    p, ci = probability_of_improvement(high, low, num_resamples=100)
    assert p == 1.0 and ci == (1.0, 1.0)
    p, ci = probability_of_improvement(low, high, num_resamples=100)
    assert p == 0.0 and ci == (0.0, 0.0)
    # Identical scores on every task: 0.5.
    assert probability_of_improvement(low, low, num_resamples=50)[0] == 0.5
    # Hand-computed on one task: pairs (x, y) with x > y count 1, ties 1/2 -> 4.5 / 6.
    x, y = [[0.2], [0.5], [0.9]], [[0.5], [0.1]]
    p, (lo, hi) = probability_of_improvement(x, y, num_resamples=200, seed=3)
    assert p == pytest.approx(4.5 / 6)
    assert lo <= p <= hi
    assert probability_of_improvement(x, y, num_resamples=200, seed=3) == (p, (lo, hi))
    with pytest.raises(ReportError, match="tasks"):
        probability_of_improvement(low, high[:, :2])


def test_bootstrapped_improvement_statistic_is_rliables():
    from rliable import metrics

    from ptsl_torchrl.analysis.stats import _improvement_probability

    rng = np.random.default_rng(5)
    for n_x, n_y in [(3, 5), (4, 4), (1, 2)]:
        # Few distinct values, so that ties and identical task columns occur.
        x = rng.integers(0, 3, size=(n_x, 6)) / 2
        y = rng.integers(0, 3, size=(n_y, 6)) / 2
        if n_x == n_y:
            y[:, 1] = x[:, 1]  # an identical task column: 0.5 in rliable
        assert _improvement_probability(x, y)[0] == pytest.approx(
            metrics.probability_of_improvement(x, y)
        )
    same = rng.uniform(size=(4, 3))
    assert _improvement_probability(same, same)[0] == metrics.probability_of_improvement(same, same)


def test_performance_profile_is_the_fraction_of_scores_above_tau():
    scores = np.array([[0.0, 0.5, 1.0, 1.0], [0.0, 0.0, 0.5, 1.0]])
    ((profile, ci),) = performance_profiles(
        {"m": scores}, [-0.1, 0.0, 0.5, 0.9], num_resamples=100
    ).values()
    np.testing.assert_allclose(profile, [1.0, 5 / 8, 3 / 8, 3 / 8])
    assert ci.shape == (2, 4)
    assert (ci[0] <= profile + 1e-12).all() and (profile <= ci[1] + 1e-12).all()


# ------------------------------------------------------------------ grouping


def test_grouping_means_and_standard_errors(runs_root: Path):
    runs = load_runs([runs_root])
    groups = group_runs(runs)
    assert list(groups) == [
        ("MT10", "paper", "care_ptsl"),
        ("MT10", "paper", "mtsac"),
        ("MT10", "mwplus", "care_ptsl"),
    ]
    assert [r.meta.seed for r in groups[("MT10", "paper", "care_ptsl")]] == [0, 1, 2]

    report = build_report(runs, steps=[0, 30000, 60000, 90000, None], num_resamples=200)
    reports = {r.key: r for r in report.groups}
    care = reports[("MT10", "paper", "care_ptsl")]
    per_seed = [np.mean(v) for v in A_FINAL.values()]  # 0.5, 0.5, 0.75
    assert care.final.steps_used == (60000, 60000, 60000)
    assert care.final.mean == pytest.approx(np.mean(per_seed))
    assert care.final.sem == pytest.approx(np.std(per_seed, ddof=1) / 3**0.5)
    # Per-task success at the final step: rows are seeds of A_FINAL.
    assert care.final.per_task["push"] == (1.0, 0.0, 1.0)
    # IQM over the 12 (seed, task) scores: five 0s and seven 1s -> middle 6 are 0, 0, 1, 1, 1, 1.
    assert care.final.scores_over == "seed x task"
    assert care.final.scores().shape == (3, 4)
    assert care.final.iqm == pytest.approx(4 / 6)
    lo, hi = care.final.iqm_ci
    assert lo <= care.final.iqm <= hi
    lo, hi = care.final.mean_ci
    assert lo <= care.final.mean <= hi

    at0, at30k, at60k, at90k, final = care.at_steps
    assert at0.mean == 0.0 and at0.sem == 0.0 and at0.iqm_ci == (0.0, 0.0)
    assert at30k.mean == pytest.approx(0.25)
    assert at60k.mean == care.final.mean and at60k.steps_used == care.final.steps_used
    # Nobody logged 90000: nearest step <= 90000 is 60000, flagged as stopped earlier.
    assert at90k.steps_used == (60000,) * 3 and at90k.stopped_before == (0, 1, 2)
    assert at60k.stopped_before == ()
    assert final.requested_step is None and final.mean == care.final.mean

    np.testing.assert_array_equal(care.curve.steps, [0, 30000, 60000])
    np.testing.assert_allclose(care.curve.mean, [0.0, 0.25, np.mean(per_seed)])
    np.testing.assert_allclose(care.curve.sem[-1], care.final.sem)


def test_nearest_logged_step_per_seed_and_seed_only_scores(runs_root: Path):
    report = build_report(load_runs([runs_root]), steps=[60000, None], num_resamples=200)
    reports = {r.key: r for r in report.groups}
    mtsac = reports[("MT10", "paper", "mtsac")]
    at60k, final = mtsac.at_steps
    # Seed 0 logged 60000, seed 1 stopped at 59990: the nearest logged step <= 60000 of each.
    assert at60k.steps_used == (60000, 59990) and at60k.stopped_before == (1,)
    assert at60k.mean == pytest.approx(0.45)
    assert at60k.sem == pytest.approx(0.05)
    # "final" is the last step both seeds logged: 30000 (60000 vs 59990 do not match).
    assert final.steps_used == (30000, 30000)
    assert final.mean == pytest.approx(0.25)
    # No per-task logs: the scores are the per-seed means (2 values: the IQM is their mean).
    assert final.per_task is None and final.scores_over == "seed"
    assert final.iqm == pytest.approx(0.25)
    # The curve only has the steps both seeds logged.
    np.testing.assert_array_equal(mtsac.curve.steps, [0, 30000])

    mwplus = reports[("MT10", "mwplus", "care_ptsl")]
    assert mwplus.final.sem is None and mwplus.final.mean == 0.25
    assert mwplus.final.iqm_ci == (0.25, 0.25)  # one seed: nothing to resample


def test_methods_are_compared_within_a_panel_only(runs_root: Path):
    report = build_report(load_runs([runs_root]), num_resamples=200)
    paper, mwplus = report.comparisons
    assert (paper.benchmark, paper.protocol, paper.methods) == (
        "MT10",
        "paper",
        ("care_ptsl", "mtsac"),
    )
    assert (mwplus.protocol, mwplus.methods, mwplus.improvements) == ("mwplus", ("care_ptsl",), ())
    # mtsac logged no per-task success, so both methods are scored by their per-seed means:
    # care_ptsl (0.5, 0.5, 0.75) beats mtsac (0.2, 0.3) in every pair.
    assert paper.scores_over == "seed"
    (imp,) = paper.improvements
    assert (imp.x, imp.y, imp.probability, imp.ci) == ("care_ptsl", "mtsac", 1.0, (1.0, 1.0))
    assert paper.steps_used == {"care_ptsl": (60000,) * 3, "mtsac": (30000, 30000)}
    profile, _ = paper.profiles["mtsac"]
    np.testing.assert_allclose(
        profile[np.isclose(paper.profile_taus, 0.25)], [0.5]
    )  # 0.3 > 0.25 > 0.2


# ------------------------------------------------------------------ outputs


def test_write_report_outputs(runs_root: Path, tmp_path: Path):
    out = tmp_path / "out"
    paths = write_report(
        [runs_root],
        out,
        steps=[0, 30000, 60000, None],
        command="python recipes/report.py runs --out out",
        report_commit="deadbeef",
        machine="unit-test machine",
        num_resamples=200,
    )
    # The curves, and rliable's figures per panel (no probability of improvement for the
    # one-method mwplus panel).
    assert sorted(p.name for p in out.glob("*.png")) == [
        "aggregate_MT10_mwplus.png",
        "aggregate_MT10_paper.png",
        "improvement_MT10_paper.png",
        "profile_MT10_mwplus.png",
        "profile_MT10_paper.png",
        "success_curve.png",
    ]
    assert set(paths) == {"png", "markdown", "json"} | {
        f"{kind}:MT10_{protocol}"
        for kind in ("aggregate", "improvement", "profile")
        for protocol in ("paper", "mwplus")
    } - {"improvement:MT10_mwplus"}
    for path in out.glob("*.png"):
        png = path.read_bytes()
        assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000, path.name

    md = paths["markdown"].read_text()
    for label in PROTOCOL_LABELS.values():
        assert label in md
    assert "deadbeef" in md and "abc1234" in md
    assert "python recipes/report.py runs --out out" in md and "unit-test machine" in md
    assert "`python recipes/train.py seed=2 \\| tee log.txt` |" in md  # "|" escaped in the table
    # The success table labels each row with its protocol.
    care_rows = [ln for ln in md.splitlines() if ln.startswith("| MT10 |") and "care_ptsl" in ln]
    assert care_rows and all("protocol (" in ln for ln in care_rows)
    # Per-task table: the mean ± s.e. over seeds of "push" is (1, 0, 1) -> 0.667 ± 0.333.
    assert "| push | 0.667 ± 0.333 |" in md
    # The mwplus run stops at 30000, before the asked 60000; one seed, so the intervals are
    # the point.
    assert (
        "| 60000 | 30000 (seed 0 stopped earlier) | 0.250 (1 seed, no s.e.) "
        "| 0.250 [0.250, 0.250] | 0.250 [0.250, 0.250] | seed |"
    ) in md
    assert "| care_ptsl | mtsac | 1.000 [1.000, 1.000] |" in md
    assert "![IQM and mean, MT10, paper protocol" in md and "(improvement_MT10_paper.png)" in md
    assert "200 resamples, seed 0" in md

    data = json.loads(paths["json"].read_text())
    groups = {(g["protocol"], g["method"]): g for g in data["groups"]}
    care = groups[("paper", "care_ptsl")]
    assert care["protocol_label"] == PROTOCOL_LABELS["paper"]
    assert care["final"]["per_task"]["push"]["mean"] == pytest.approx(2 / 3)
    assert care["curve"]["steps"] == [0, 30000, 60000]
    assert groups[("mwplus", "care_ptsl")]["curve"]["sem"] == [None, None]
    assert care["final"]["iqm"] == pytest.approx(4 / 6)
    assert care["final"]["scores_over"] == "seed x task"
    assert data["bootstrap"]["library"] == "rliable 1.2.0"
    paper = data["comparisons"][0]
    assert paper["probability_of_improvement"] == [
        {"x": "care_ptsl", "y": "mtsac", "probability": 1.0, "ci": [1.0, 1.0]}
    ]
    assert len(paper["performance_profile"]["methods"]["mtsac"]["fraction_above"]) == 21

    # The same runs and bootstrap seed give the same numbers.
    again = write_report(
        [runs_root],
        tmp_path / "again",
        steps=[0, 30000, 60000, None],
        command="python recipes/report.py runs --out out",
        report_commit="deadbeef",
        machine="unit-test machine",
        num_resamples=200,
    )
    assert again["json"].read_text() == paths["json"].read_text()


@pytest.mark.parametrize(
    "case, message",
    [
        ("empty", "no run found"),
        ("missing_metric", "is missing or empty"),
        ("inconsistent_tasks", "inconsistent task lists"),
        ("partial_tasks", "per-task success is missing"),
        ("bad_protocol", "allowed: \\['mwplus', 'paper'\\] or 'custom: <settings>'"),
        ("duplicate_seed", "appear more than once"),
        ("no_csv", "no CSV logs found"),
        ("run_name_mismatch", "csv/ holds \\['m__MT10__paper__s0'\\], but run_name is 'other'"),
    ],
)
def test_bad_input_raises(tmp_path: Path, case: str, message: str):
    root = tmp_path / "runs"
    root.mkdir()
    ok = {0: 0.0, 10: 0.5}
    if case == "missing_metric":
        run = make_run(root, method="m", seed=0, success=ok)
        (run / "csv" / run.name / "scalars" / f"{SUCCESS_METRIC}.csv").unlink()
    elif case == "inconsistent_tasks":
        make_run(root, method="a", seed=0, success=ok)
        make_run(root, method="b", seed=0, success=ok, tasks=TASKS[:3])
    elif case == "partial_tasks":
        make_run(root, method="m", seed=0, success=ok, task_success={"reach": ok})
    elif case == "bad_protocol":
        make_run(root, method="m", seed=0, success=ok, protocol="v1")
    elif case == "duplicate_seed":
        make_run(root / "x", method="m", seed=0, success=ok)
        make_run(root / "y", method="m", seed=0, success=ok)
    elif case == "no_csv":
        run = make_run(root, method="m", seed=0, success=ok)
        shutil.rmtree(run / "csv")
    elif case == "run_name_mismatch":
        run = make_run(root, method="m", seed=0, success=ok)
        meta = json.loads((run / "run_meta.json").read_text())
        (run / "run_meta.json").write_text(json.dumps(meta | {"run_name": "other"}))
    with pytest.raises(ReportError, match=message):
        build_report(load_runs(find_run_dirs([root])))


# ------------------------------------------------- steps to threshold, α and entropy

PAPER = PROTOCOL_LABELS["paper"]


@pytest.fixture
def sanity_root(tmp_path: Path) -> Path:
    """Single-task runs, as a sanity suite writes them: each run's benchmark is its task."""
    root = tmp_path / "sanity"
    reach = {"benchmark": "reach-v3", "tasks": ("reach-v3",)}
    make_run(
        root,
        method="mtsac",
        seed=0,
        success={0: 0.0, 10000: 0.5, 20000: 0.9, 30000: 1.0},
        extra={
            ELAPSED_METRIC: {20000: 300.0, 30000: 738.0},  # 12.3 min
            ALPHA_METRIC: {5000: 1.0, 15000: 0.1, 25000: 0.01},
            ENTROPY_METRIC: {5000: 2.0, 15000: 0.5, 25000: -1.0},
        },
        **reach,
    )
    make_run(
        root,
        method="mtsac",
        seed=1,
        success={0: 0.0, 10000: 0.95, 20000: 0.8, 30000: 0.85},
        extra={ALPHA_METRIC: {5000: 0.5, 15000: 0.2, 25000: 0.02}},  # no wall time, no entropy
        **reach,
    )
    make_run(
        root,
        method="mtsac",
        seed=0,
        success={0: 0.0, 30000: 0.4},
        extra={ELAPSED_METRIC: {30000: 7200.0}},
        benchmark="push-v3",
        tasks=("push-v3",),
    )
    return root


def test_first_step_reaching_a_threshold_and_final_success(sanity_root: Path):
    runs = {(r.meta.benchmark, r.meta.seed): r for r in load_runs([sanity_root])}
    r0, r1, push = runs[("reach-v3", 0)], runs[("reach-v3", 1)], runs[("push-v3", 0)]
    assert r0.first_step_reaching(0.9) == 20000  # exactly the threshold counts
    assert r1.first_step_reaching(0.9) == 10000  # the first step, though it drops later
    assert push.first_step_reaching(0.9) is None and push.first_step_reaching(0.4) == 30000
    assert (r0.final_success, r1.final_success, push.final_success) == (1.0, 0.85, 0.4)
    assert (r0.wall_time_s, r1.wall_time_s, push.wall_time_s) == (738.0, None, 7200.0)
    # The optional metrics a run logged, and only those.
    assert set(r0.scalars) == {ALPHA_METRIC, ENTROPY_METRIC, ELAPSED_METRIC}
    assert set(r1.scalars) == {ALPHA_METRIC} and set(push.scalars) == {ELAPSED_METRIC}
    # A mean over tasks that is the threshold up to rounding reaches it.
    assert Series.from_pairs([(0, 0.1), (5, 0.3 * 3)]).values[-1] < 0.9
    near = make_run(
        sanity_root / "near", method="m", seed=0, success={0: 0.1, 5: 0.3 * 3}, tasks=("t",)
    )
    assert load_run(near).first_step_reaching(0.9) == 5

    report = build_report(list(runs.values()), num_resamples=20)
    groups = {rep.key.benchmark: rep for rep in report.groups}
    t = groups["reach-v3"].to_threshold
    assert (t.threshold, t.seeds, t.first_steps, t.reached) == (0.9, (0, 1), (20000, 10000), 2)
    assert t.final_success == (1.0, 0.85) and t.final_steps == (30000, 30000)
    assert t.wall_time_s == (738.0, None)
    t = groups["push-v3"].to_threshold
    assert (t.first_steps, t.reached, t.wall_time_s) == ((None,), 0, (7200.0,))
    with pytest.raises(ReportError, match="threshold must be a success rate"):
        build_report(list(runs.values()), threshold=1.5, num_resamples=20)


def test_wall_time_format():
    assert format_duration(None) == "–"
    assert format_duration(42.4) == "42 s"
    assert format_duration(738.0) == "12.3 min"
    assert format_duration(7200.0) == "2.0 h"


def test_alpha_and_entropy_trajectories(tmp_path: Path):
    root = tmp_path / "runs"
    # The seeds log alpha at different steps: their values are interpolated onto the steps
    # (of either seed) that both cover, 5 and 10.
    make_run(root, method="m", seed=0, success={0: 0.0}, extra={ALPHA_METRIC: {0: 1.0, 10: 0.5}})
    make_run(root, method="m", seed=1, success={0: 0.0}, extra={ALPHA_METRIC: {5: 0.8, 20: 0.2}})
    make_run(root, method="m", seed=2, success={0: 0.0})  # logged neither
    (rep,) = build_report(load_runs([root]), num_resamples=20).groups
    assert list(rep.train_curves) == [ALPHA_METRIC]
    mc = rep.train_curves[ALPHA_METRIC]
    assert mc.seeds == (0, 1)
    np.testing.assert_array_equal(mc.steps, [5, 10])
    np.testing.assert_allclose(mc.mean, [(0.75 + 0.8) / 2, (0.5 + 0.6) / 2])
    np.testing.assert_allclose(mc.low, [0.75, 0.5])
    np.testing.assert_allclose(mc.high, [0.8, 0.6])
    assert mc.final_per_seed == (0.5, 0.2) and mc.final_steps == (10, 20)
    assert mc.final_mean == pytest.approx(0.35)


def test_report_steps_to_threshold_and_alpha_entropy(sanity_root: Path, tmp_path: Path):
    paths = write_report(
        [sanity_root], tmp_path / "out", command="c", report_commit="x", num_resamples=20
    )
    assert paths["alpha_entropy"] == tmp_path / "out" / "alpha_entropy.png"
    png = paths["alpha_entropy"].read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000

    md = paths["markdown"].read_text()
    assert "## Steps to success ≥ 0.9" in md
    assert (
        f"| mtsac | reach-v3 | {PAPER} | 2 / 2 | s0: 20000, s1: 10000 "
        "| s0: 1.000 (30000), s1: 0.850 (30000) | s0: 12.3 min, s1: – |"
    ) in md
    assert (
        f"| mtsac | push-v3 | {PAPER} | 0 / 1 | s0: not reached | s0: 0.400 (30000) | s0: 2.0 h |"
        in md
    )
    # The runs table: last step, final success, first step >= 0.9, wall time.
    assert "| last step | final success | first step ≥ 0.9 | wall time |" in md
    assert "| 30000 | 1.000 | 20000 | 12.3 min |" in md
    assert "| 30000 | 0.850 | 10000 | – |" in md
    assert "| 30000 | 0.400 | not reached | 2.0 h |" in md
    assert "![α and policy entropy vs steps per task](alpha_entropy.png)" in md
    # Final alpha: mean of (0.01, 0.02) and its range; entropy from seed 0 only.
    assert (
        f"| reach-v3 | {PAPER} | mtsac | 0.015 [0.01, 0.02] (n=2, step 25000) "
        "| -1 (n=1, step 25000) |"
    ) in md
    assert "| push-v3 |" not in md.split("## Entropy temperature")[1].split("##")[0]

    data = json.loads(paths["json"].read_text())
    assert data["threshold"] == 0.9
    groups = {g["benchmark"]: g for g in data["groups"]}
    reach, push = groups["reach-v3"], groups["push-v3"]
    assert reach["to_threshold"] == {
        "threshold": 0.9,
        "seeds": [0, 1],
        "reached": 2,
        "first_step": [20000, 10000],
        "final_step": [30000, 30000],
        "final_success": [1.0, 0.85],
        "wall_time_s": [738.0, None],
    }
    assert push["to_threshold"]["first_step"] == [None] and push["to_threshold"]["reached"] == 0
    run0, run1 = reach["runs"]
    assert (run0["first_step_at_threshold"], run0["final_success"], run0["wall_time_s"]) == (
        20000,
        1.0,
        738.0,
    )
    assert run1["wall_time_s"] is None and run1["final_step"] == 30000
    alpha = reach["train_metrics"][ALPHA_METRIC]
    assert alpha["seeds"] == [0, 1] and alpha["final_mean"] == pytest.approx(0.015)
    assert alpha["final_per_seed"] == [0.01, 0.02] and alpha["steps"] == [5000, 15000, 25000]
    assert alpha["min"] == [0.5, 0.1, 0.01] and alpha["max"] == [1.0, 0.2, 0.02]
    entropy = reach["train_metrics"][ENTROPY_METRIC]
    assert entropy["seeds"] == [0] and entropy["final_mean"] == -1.0
    assert push["train_metrics"] == {}


def test_no_alpha_entropy_figure_without_the_metrics(runs_root: Path, tmp_path: Path):
    out = tmp_path / "out"
    paths = write_report([runs_root], out, command="c", report_commit="x", num_resamples=20)
    assert "alpha_entropy" not in paths and not (out / "alpha_entropy.png").exists()
    md = paths["markdown"].read_text()
    assert "alpha_entropy" not in md and "Entropy temperature" not in md
    # Runs without time/elapsed_s: no wall time.
    assert all(g["train_metrics"] == {} for g in json.loads(paths["json"].read_text())["groups"])
    assert "| 60000 | 0.750 | not reached | – |" in md  # care_ptsl seed 2 ends at 0.75


def _load_cli():
    spec = importlib.util.spec_from_file_location("report_cli", REPO / "recipes" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_writes_report_in_process(runs_root: Path, tmp_path: Path, capsys):
    cli = _load_cli()
    out = tmp_path / "out"
    argv = [str(runs_root), "--out", str(out), "--steps", "0,30_000,final"]
    assert cli.main([*argv, "--bootstrap-resamples", "100"]) == 0
    assert (out / "success_curve.png").stat().st_size > 0
    md = (out / "report.md").read_text()
    assert "--steps 0,30_000,final" in md and "| final (last common) |" in md
    assert str(out / "report.json") in capsys.readouterr().out


def test_cli_exit_code_on_bad_input(tmp_path: Path):
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = subprocess.run(
        [sys.executable, str(REPO / "recipes" / "report.py"), str(empty), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "no run found" in proc.stderr
    assert not (tmp_path / "report.md").exists()


def test_cli_custom_threshold(sanity_root: Path, tmp_path: Path, capsys):
    cli = _load_cli()
    out = tmp_path / "out"
    argv = [str(sanity_root), "--out", str(out), "--bootstrap-resamples", "20"]
    assert cli.main([*argv, "--threshold", "0.4"]) == 0
    md = (out / "report.md").read_text()
    assert "## Steps to success ≥ 0.4" in md and "--threshold 0.4" in md
    assert "| 1 / 1 | s0: 30000 |" in md  # push-v3 reaches 0.4 at its last eval
    assert "| 2 / 2 | s0: 10000, s1: 10000 |" in md
    data = json.loads((out / "report.json").read_text())
    assert data["threshold"] == 0.4
    assert {g["benchmark"]: g["to_threshold"]["reached"] for g in data["groups"]} == {
        "push-v3": 1,
        "reach-v3": 2,
    }
    capsys.readouterr()
    for bad in ("1.5", "high"):
        with pytest.raises(SystemExit) as err:
            cli.main([*argv, "--threshold", bad])
        assert err.value.code == 2
        assert "a success rate in [0, 1]" in capsys.readouterr().err


def test_cli_rejects_bad_steps(tmp_path: Path, capsys):
    cli = _load_cli()
    with pytest.raises(SystemExit) as err:
        cli.main([str(tmp_path), "--out", str(tmp_path), "--steps", "0,last"])
    assert err.value.code == 2
    assert "allowed are non-negative integers and 'final'" in capsys.readouterr().err


if __name__ == "__main__":
    pytest.main([__file__])
