"""From loaded runs to the numbers of a report: curves, step summaries and method comparisons.

Runs are grouped by (benchmark, protocol, method), the seeds being the replicates. For each group
the report has its mean success curve over seeds with standard errors (the PTSL paper's training
curves, Sec. IV-C) and, at each requested step, mean ± standard error over seeds (the paper's
Tables I-III) plus the IQM and mean with stratified-bootstrap confidence intervals
(:mod:`.stats`). Groups of one (benchmark, protocol), a *panel*, are compared at their final
step: probability of improvement of every pair of methods and performance profiles. Groups of
different panels are never compared: Meta-World protocols give numbers that are not comparable.

Each group also has its *steps to threshold* (:class:`ThresholdSummary`: per seed, the first eval
step whose success reaches a threshold, the final success and the wall time; what a single-task
sanity suite reports) and, when its runs logged them, the trajectories of SAC's temperature and
policy entropy (:class:`MetricCurve`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ptsl_torchrl.protocols import protocol_label

from .runs import (
    ALPHA_METRIC,
    ENTROPY_METRIC,
    PER_TASK_SUCCESS_PREFIX,
    SUCCESS_METRIC,
    GroupKey,
    ReportError,
    Run,
    group_runs,
)
from .stats import (
    DEFAULT_RESAMPLES,
    Interval,
    aggregate_estimates,
    performance_profiles,
    probability_of_improvement,
    standard_error,
)

__all__ = [
    "DEFAULT_THRESHOLD",
    "PROFILE_TAUS",
    "TRAIN_CURVE_METRICS",
    "Curve",
    "GroupReport",
    "Improvement",
    "MetricCurve",
    "PanelComparison",
    "Report",
    "StepSummary",
    "ThresholdSummary",
    "build_report",
]

#: Success thresholds of the performance profiles.
PROFILE_TAUS = np.linspace(0.0, 1.0, 21)
#: Success rate that a run has to reach in the steps-to-threshold summary, by default.
DEFAULT_THRESHOLD = 0.9
#: Training metrics whose trajectories the report summarizes, when runs logged them.
TRAIN_CURVE_METRICS = (ALPHA_METRIC, ENTROPY_METRIC)

ScoresOver = Literal["seed x task", "seed"]


@dataclass(frozen=True)
class Curve:
    """Mean success over seeds at the eval steps that all seeds logged.

    Attributes:
        steps: shape ``(K,)``, env steps per task.
        mean: shape ``(K,)``, mean over seeds.
        sem: shape ``(K,)``, standard error over seeds (``nan`` with a single seed).
    """

    steps: np.ndarray
    mean: np.ndarray
    sem: np.ndarray


@dataclass(frozen=True)
class StepSummary:
    """Success of one group at one requested step.

    Attributes:
        requested_step: the step asked for, or ``None`` for the group's last common step (the
            last step that every seed logged).
        available: ``False`` when some seed has no logged step ``<=`` the requested one; all
            numbers are then ``None``.
        stopped_before: seeds whose last logged step is before the requested step; their value
            is the one at their last step, so the summary mixes training lengths.
        steps_used: per seed, the logged step used (the largest one ``<=`` the requested step).
        per_seed: per seed, the mean success at ``steps_used``.
        mean: mean of ``per_seed``.
        sem: standard error of ``per_seed`` (``std(ddof=1) / sqrt(n)``), ``None`` for one seed.
        mean_ci: ``(low, high)`` stratified-bootstrap interval of the mean of the scores.
        iqm: interquartile mean of the scores.
        iqm_ci: ``(low, high)`` stratified-bootstrap interval of the IQM.
        scores_over: ``"seed x task"`` when the scores are all (seed, task) success rates,
            ``"seed"`` when they are the per-seed mean success (no per-task success logged).
        per_task: task name -> per-seed success at ``steps_used``; ``None`` without per-task logs.
    """

    requested_step: int | None
    available: bool
    stopped_before: tuple[int, ...] = ()
    steps_used: tuple[int, ...] = ()
    per_seed: tuple[float, ...] = ()
    mean: float | None = None
    sem: float | None = None
    mean_ci: Interval | None = None
    iqm: float | None = None
    iqm_ci: Interval | None = None
    scores_over: ScoresOver | None = None
    per_task: Mapping[str, tuple[float, ...]] | None = None

    def scores(self, over: ScoresOver | None = None) -> np.ndarray:
        """The score matrix, shape ``(n_seeds, n_tasks)`` or ``(n_seeds, 1)``.

        Args:
            over: ``"seed"`` for the per-seed mean success even when per-task success exists;
                by default :attr:`scores_over`.
        """
        if not self.available:
            raise ReportError(f"no scores at step {self.requested_step}: not available")
        if (over or self.scores_over) == "seed x task" and self.per_task is not None:
            return np.array(list(self.per_task.values()), dtype=np.float64).T  # [n_seeds, T]
        return np.array(self.per_seed, dtype=np.float64)[:, None]  # [n_seeds, 1]

    def task_mean_sem(self, task: str) -> tuple[float, float | None]:
        """Mean and standard error over seeds of one task's success."""
        if self.per_task is None:
            raise ReportError("no per-task success")
        vals = self.per_task[task]
        sem = standard_error(vals)
        return float(np.mean(vals)), (None if math.isnan(sem) else sem)


@dataclass(frozen=True)
class ThresholdSummary:
    """When each seed of a group first reached a success threshold, and where it ended.

    Attributes:
        threshold: the success rate to reach.
        seeds: the group's seeds, in increasing order.
        first_steps: per seed, the first eval step with success ``>= threshold``; ``None`` for a
            seed that never reached it.
        final_steps: per seed, its last eval step.
        final_success: per seed, its success at its last eval step.
        wall_time_s: per seed, its training wall time in seconds (last ``time/elapsed_s``);
            ``None`` where the run did not log it.
    """

    threshold: float
    seeds: tuple[int, ...]
    first_steps: tuple[int | None, ...]
    final_steps: tuple[int, ...]
    final_success: tuple[float, ...]
    wall_time_s: tuple[float | None, ...]

    @property
    def reached(self) -> int:
        """How many seeds reached the threshold."""
        return sum(step is not None for step in self.first_steps)


@dataclass(frozen=True)
class MetricCurve:
    """One training metric of a group over env steps per task: mean and range over seeds.

    Seeds log training metrics at their own steps, so each seed's values are linearly
    interpolated onto the union of the logged steps within the range that every seed covers.

    Attributes:
        metric: the metric name (e.g. ``train/alpha``).
        seeds: the seeds that logged the metric (a subset of the group's seeds).
        steps: shape ``(K,)``, env steps per task.
        mean: shape ``(K,)``, mean over ``seeds``.
        low: shape ``(K,)``, minimum over ``seeds``.
        high: shape ``(K,)``, maximum over ``seeds``.
        final_steps: per seed of ``seeds``, its last logged step of the metric.
        final_per_seed: per seed of ``seeds``, its value at that step.
    """

    metric: str
    seeds: tuple[int, ...]
    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    final_steps: tuple[int, ...]
    final_per_seed: tuple[float, ...]

    @property
    def final_mean(self) -> float:
        """Mean over seeds of each seed's last logged value."""
        return float(np.mean(self.final_per_seed))


@dataclass(frozen=True)
class GroupReport:
    """Everything the report says about one (benchmark, protocol, method) group.

    Attributes:
        to_threshold: the steps-to-threshold summary of the group's seeds.
        train_curves: metric name -> :class:`MetricCurve`, for the :data:`TRAIN_CURVE_METRICS`
            that some seed of the group logged.
    """

    key: GroupKey
    runs: tuple[Run, ...]
    task_names: tuple[str, ...]
    curve: Curve
    final: StepSummary
    at_steps: tuple[StepSummary, ...]
    to_threshold: ThresholdSummary
    train_curves: Mapping[str, MetricCurve] = field(default_factory=dict)
    warnings: tuple[str, ...] = field(default=())

    @property
    def seeds(self) -> tuple[int, ...]:
        """Seeds of the group's runs, in increasing order."""
        return tuple(run.meta.seed for run in self.runs)

    @property
    def protocol_label(self) -> str:
        """Human-readable protocol label."""
        return protocol_label(self.key.protocol)


@dataclass(frozen=True)
class Improvement:
    """``P(X > Y)``: probability that a run of method X beats a run of Y on a task."""

    x: str
    y: str
    probability: float
    ci: Interval


@dataclass(frozen=True)
class PanelComparison:
    """The methods of one (benchmark, protocol) compared at each method's final step.

    Attributes:
        benchmark, protocol: the panel.
        methods: method names, in report order.
        scores_over: ``"seed x task"`` when every method logged per-task success, else
            ``"seed"`` (per-seed mean success, so that all methods are scored alike).
        steps_used: method -> the steps used per seed (its final summary's).
        improvements: every pair ``(X, Y)`` of methods, X before Y in report order.
        profile_taus: thresholds of the performance profiles.
        profiles: method -> ``(profile, ci)``, see :func:`.stats.performance_profiles`.
    """

    benchmark: str
    protocol: str
    methods: tuple[str, ...]
    scores_over: ScoresOver
    steps_used: Mapping[str, tuple[int, ...]]
    improvements: tuple[Improvement, ...]
    profile_taus: np.ndarray
    profiles: Mapping[str, tuple[np.ndarray, np.ndarray]]

    @property
    def protocol_label(self) -> str:
        """Human-readable protocol label."""
        return protocol_label(self.protocol)


@dataclass(frozen=True)
class Report:
    """All groups and panel comparisons of a report, with the bootstrap settings and the
    success threshold used."""

    groups: tuple[GroupReport, ...]
    comparisons: tuple[PanelComparison, ...]
    num_resamples: int
    bootstrap_seed: int
    confidence: float = 0.95
    threshold: float = DEFAULT_THRESHOLD

    @property
    def runs(self) -> tuple[Run, ...]:
        """Every run of the report."""
        return tuple(run for rep in self.groups for run in rep.runs)

    def panels(self) -> dict[tuple[str, str], list[GroupReport]]:
        """Groups by (benchmark, protocol), in report order."""
        return _panels(self.groups)


def _panels(groups: Sequence[GroupReport]) -> dict[tuple[str, str], list[GroupReport]]:
    panels: dict[tuple[str, str], list[GroupReport]] = {}
    for rep in groups:
        panels.setdefault((rep.key.benchmark, rep.key.protocol), []).append(rep)
    return panels


def _curve(runs: Sequence[Run]) -> Curve:
    common = runs[0].success.steps
    for run in runs[1:]:
        common = np.intersect1d(common, run.success.steps)
    if not common.size:
        raise ReportError(
            f"{GroupKey(runs[0].meta.benchmark, runs[0].meta.protocol, runs[0].meta.method)}: "
            "the seeds share no eval step, so no mean curve can be drawn"
        )
    table = np.stack(
        [r.success.values[np.searchsorted(r.success.steps, common)] for r in runs]
    )  # [n_seeds, K]
    sem = (
        table.std(axis=0, ddof=1) / math.sqrt(len(runs))
        if len(runs) > 1
        else np.full(common.shape, math.nan)
    )
    return Curve(steps=common, mean=table.mean(axis=0), sem=sem)


def _to_threshold(runs: Sequence[Run], threshold: float) -> ThresholdSummary:
    return ThresholdSummary(
        threshold=threshold,
        seeds=tuple(r.meta.seed for r in runs),
        first_steps=tuple(r.first_step_reaching(threshold) for r in runs),
        final_steps=tuple(r.success.last_step for r in runs),
        final_success=tuple(r.final_success for r in runs),
        wall_time_s=tuple(r.wall_time_s for r in runs),
    )


def _metric_curve(runs: Sequence[Run], metric: str) -> MetricCurve | None:
    # None when no seed logged the metric, or when the seeds' logged ranges do not overlap.
    logged = [(r.meta.seed, r.scalars[metric]) for r in runs if metric in r.scalars]
    if not logged:
        return None
    start = max(int(s.steps[0]) for _, s in logged)
    stop = min(int(s.steps[-1]) for _, s in logged)
    if start > stop:
        return None
    union = np.unique(np.concatenate([s.steps for _, s in logged]))
    grid = union[(union >= start) & (union <= stop)]
    table = np.stack([np.interp(grid, s.steps, s.values) for _, s in logged])  # [n_seeds, K]
    return MetricCurve(
        metric=metric,
        seeds=tuple(seed for seed, _ in logged),
        steps=grid,
        mean=table.mean(axis=0),
        low=table.min(axis=0),
        high=table.max(axis=0),
        final_steps=tuple(s.last_step for _, s in logged),
        final_per_seed=tuple(float(s.values[-1]) for _, s in logged),
    )


def _summarize(
    runs: Sequence[Run],
    requested: int | None,
    tasks: Sequence[str],
    curve: Curve,
    *,
    num_resamples: int,
    bootstrap_seed: int,
    confidence: float,
) -> StepSummary:
    # "final" is the last step that every seed logged, the last point of the mean curve.
    target = int(curve.steps[-1]) if requested is None else requested
    picks = [p for r in runs if (p := r.success.at_or_before(target)) is not None]
    if len(picks) < len(runs):  # a seed whose first eval comes after the asked step
        return StepSummary(requested_step=requested, available=False)
    stopped_before = tuple(r.meta.seed for r in runs if r.success.last_step < target)
    steps_used = tuple(step for step, _ in picks)
    per_seed = tuple(value for _, value in picks)

    per_task: dict[str, tuple[float, ...]] | None = None
    if all(r.task_success for r in runs):
        per_task = {}
        for task in tasks:
            vals = []
            for run, step in zip(runs, steps_used, strict=True):
                value = run.task_success[task].exactly_at(step)
                if value is None:
                    raise ReportError(
                        f"{run.path}: {PER_TASK_SUCCESS_PREFIX}{task} was not logged at step "
                        f"{step}, where {SUCCESS_METRIC} was"
                    )
                vals.append(value)
            per_task[task] = tuple(vals)
    sem = standard_error(per_seed)
    summary = StepSummary(
        requested_step=requested,
        available=True,
        stopped_before=stopped_before,
        steps_used=steps_used,
        per_seed=per_seed,
        mean=float(np.mean(per_seed)),
        sem=None if math.isnan(sem) else sem,
        scores_over="seed x task" if per_task is not None else "seed",
        per_task=per_task,
    )
    est = aggregate_estimates(
        {"scores": summary.scores()},
        num_resamples=num_resamples,
        confidence=confidence,
        seed=bootstrap_seed,
    )["scores"]
    return dataclasses.replace(summary, mean_ci=est.mean_ci, iqm=est.iqm, iqm_ci=est.iqm_ci)


def _compare(
    reps: Sequence[GroupReport], *, num_resamples: int, bootstrap_seed: int, confidence: float
) -> PanelComparison:
    over: ScoresOver = "seed x task" if all(r.final.per_task is not None for r in reps) else "seed"
    scores = {r.key.method: r.final.scores(over) for r in reps}
    kw = {"num_resamples": num_resamples, "confidence": confidence, "seed": bootstrap_seed}
    improvements = []
    for a, b in itertools.combinations(scores, 2):
        p, ci = probability_of_improvement(scores[a], scores[b], **kw)
        improvements.append(Improvement(x=a, y=b, probability=p, ci=ci))
    return PanelComparison(
        benchmark=reps[0].key.benchmark,
        protocol=reps[0].key.protocol,
        methods=tuple(scores),
        scores_over=over,
        steps_used={r.key.method: r.final.steps_used for r in reps},
        improvements=tuple(improvements),
        profile_taus=PROFILE_TAUS,
        profiles=performance_profiles(scores, PROFILE_TAUS, **kw),
    )


def build_report(
    runs: Sequence[Run],
    *,
    steps: Sequence[int | None] = (None,),
    num_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = 0,
    confidence: float = 0.95,
    threshold: float = DEFAULT_THRESHOLD,
) -> Report:
    """Groups runs and computes every curve, step summary and panel comparison.

    Args:
        runs: loaded runs (:func:`.runs.load_runs`).

    Keyword Args:
        steps: env steps per task at which to summarize success; ``None`` means the group's last
            common step (the last step every seed logged). For each seed the largest logged step
            ``<=`` the requested one is used.
        num_resamples: bootstrap resamples of every confidence interval.
        bootstrap_seed: seed of the bootstrap; the same runs and seed give the same report.
        confidence: coverage of the confidence intervals.
        threshold: success rate of the steps-to-threshold summary, in ``[0, 1]``.

    Returns:
        The :class:`Report`, groups sorted by (benchmark, protocol, method).
    """
    for s in steps:
        if s is not None and (not isinstance(s, int) or s < 0):
            raise ReportError(f"steps must be non-negative integers or None (final), got {s!r}")
    if not (isinstance(threshold, int | float) and 0.0 <= threshold <= 1.0):
        raise ReportError(f"threshold must be a success rate in [0, 1], got {threshold!r}")
    kw = {
        "num_resamples": num_resamples,
        "bootstrap_seed": bootstrap_seed,
        "confidence": confidence,
    }
    groups = []
    panel_tasks: dict[tuple[str, str], tuple[str, ...]] = {}
    for key, members in group_runs(runs).items():
        # One task order per panel, so that score matrices of a panel line up column by column.
        tasks = panel_tasks.setdefault((key.benchmark, key.protocol), members[0].meta.task_names)
        curve = _curve(members)
        warnings = []
        if curve.steps[0] != 0:
            warnings.append(
                f"{key.method} on {key.benchmark} ({key.protocol}): no common step-0 "
                "(untrained policy) evaluation; the curve starts at "
                f"step {int(curve.steps[0])}"
            )
        final = _summarize(members, None, tasks, curve, **kw)
        train_curves = {}
        for metric in TRAIN_CURVE_METRICS:
            mc = _metric_curve(members, metric)
            if mc is not None:
                train_curves[metric] = mc
            elif any(metric in r.scalars for r in members):
                warnings.append(
                    f"{key.method} on {key.benchmark} ({key.protocol}): the seeds' {metric} "
                    "logs cover no common step range; no mean trajectory"
                )
        groups.append(
            GroupReport(
                key=key,
                runs=tuple(members),
                task_names=tasks,
                curve=curve,
                final=final,
                at_steps=tuple(
                    final if s is None else _summarize(members, s, tasks, curve, **kw)
                    for s in steps
                ),
                to_threshold=_to_threshold(members, float(threshold)),
                train_curves=train_curves,
                warnings=tuple(warnings),
            )
        )
    return Report(
        groups=tuple(groups),
        comparisons=tuple(_compare(reps, **kw) for reps in _panels(groups).values()),
        num_resamples=num_resamples,
        bootstrap_seed=bootstrap_seed,
        confidence=confidence,
        threshold=float(threshold),
    )
