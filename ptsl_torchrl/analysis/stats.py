"""Aggregate statistics of score matrices, computed with rliable.

A *score matrix* has shape ``(n_runs, n_tasks)``: one row per seed, one column per task (or a
single column of per-seed mean success when no per-task success was logged). The aggregates and
their uncertainty follow Agarwal et al., *Deep RL at the Edge of the Statistical Precipice*
(NeurIPS 2021, https://arxiv.org/abs/2108.13264), through its reference library rliable:

* the interquartile mean (IQM, ``rliable.metrics.aggregate_iqm``) and the mean
  (``rliable.metrics.aggregate_mean``) of all (run, task) scores, each with a percentile
  stratified-bootstrap confidence interval (``rliable.library.get_interval_estimates``): every
  resample draws runs with replacement separately for each task;
* the probability of improvement ``P(X > Y)`` (``rliable.metrics.probability_of_improvement``),
  with a bootstrap that resamples the runs of X and of Y independently;
* performance profiles (``rliable.library.create_performance_profile``): the fraction of
  (run, task) scores above each threshold.

rliable's bootstrap draws its resamples from NumPy's global random generator, whatever
``random_state`` it is given. Every function here therefore seeds that generator with its
``seed`` argument for the duration of the call and restores its previous state afterwards: the
same inputs and seed give the same intervals.

rliable (with pandas, statsmodels and seaborn below it) is imported on first use, so importing
this module stays cheap.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .runs import ReportError

__all__ = [
    "DEFAULT_RESAMPLES",
    "AggregateEstimate",
    "Interval",
    "aggregate_estimates",
    "interquartile_mean",
    "performance_profiles",
    "probability_of_improvement",
    "standard_error",
]

#: Bootstrap resamples by default: enough for 95 % percentile intervals stable to about 0.01,
#: few enough that a report of a handful of methods takes seconds.
DEFAULT_RESAMPLES = 1000

Interval = tuple[float, float]


@dataclass(frozen=True)
class AggregateEstimate:
    """IQM and mean of one score matrix, each with its bootstrap confidence interval."""

    iqm: float
    iqm_ci: Interval
    mean: float
    mean_ci: Interval


@contextlib.contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _check_bootstrap_args(num_resamples: int, confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ReportError(f"confidence must be in (0, 1), got {confidence}")
    if num_resamples < 1:
        raise ReportError(f"num_resamples must be >= 1, got {num_resamples}")


def _score_matrix(scores: Sequence[Sequence[float]] | np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.size == 0:
        raise ReportError(f"{what} expects a non-empty (runs, tasks) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ReportError(f"{what}: scores must be finite")
    return x


def _interval(bounds: np.ndarray) -> Interval:
    return float(bounds[0]), float(bounds[1])


def standard_error(values: Sequence[float] | np.ndarray) -> float:
    """Standard error of the mean, ``std(ddof=1) / sqrt(n)``; ``nan`` for fewer than 2 values."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size < 2:
        return math.nan
    return float(x.std(ddof=1) / math.sqrt(x.size))


def interquartile_mean(scores: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean of all scores pooled: rliable's ``aggregate_iqm``.

    A 25 % trimmed mean (``scipy.stats.trim_mean(scores, 0.25)``): ``floor(n / 4)`` scores are
    dropped at each end of the sorted scores; with fewer than 4 scores it is the plain mean.

    Examples:
        >>> interquartile_mean([0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0, 1.0])
        0.7
    """
    from rliable import metrics

    x = np.asarray(scores, dtype=np.float64)
    if not x.size:
        raise ReportError("interquartile_mean of no scores")
    return float(metrics.aggregate_iqm(x))


def aggregate_estimates(
    score_dict: Mapping[str, Sequence[Sequence[float]] | np.ndarray],
    *,
    num_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, AggregateEstimate]:
    """IQM and mean of each score matrix with stratified-bootstrap confidence intervals.

    Args:
        score_dict: name -> score matrix of shape ``(n_runs, n_tasks)``; a 1-d array is one task.

    Keyword Args:
        num_resamples: bootstrap resamples.
        confidence: the intervals' coverage, in ``(0, 1)``.
        seed: seed of the resampling; the same seed gives the same intervals.

    Returns:
        name -> :class:`AggregateEstimate`, in the order of ``score_dict``.
    """
    from rliable import library, metrics

    _check_bootstrap_args(num_resamples, confidence)
    matrices = {k: _score_matrix(v, "aggregate_estimates") for k, v in score_dict.items()}

    def iqm_and_mean(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    out = {}
    # One call per matrix, each from the same seed: a group's interval does not depend on which
    # other groups are in the report.
    for name, x in matrices.items():
        with _global_numpy_seed(seed):
            points, intervals = library.get_interval_estimates(
                {name: x},
                iqm_and_mean,
                reps=num_resamples,
                confidence_interval_size=confidence,
            )
        (iqm, mean), ci = points[name], intervals[name]  # ci: [2 (low, high), 2 (iqm, mean)]
        out[name] = AggregateEstimate(
            iqm=float(iqm),
            iqm_ci=_interval(ci[:, 0]),
            mean=float(mean),
            mean_ci=_interval(ci[:, 1]),
        )
    return out


def _improvement_probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    # rliable's probability_of_improvement without a scipy call per task: the Mann-Whitney
    # U / (n_x n_y) of each task is the fraction of (run of X, run of Y) pairs where X scores
    # higher, ties counting one half (identical columns give exactly 0.5, as in rliable).
    diff = x[:, None, :] - y[None, :, :]  # [n_x, n_y, T]
    per_task = (diff > 0).mean(axis=(0, 1)) + 0.5 * (diff == 0).mean(axis=(0, 1))  # [T]
    return np.array([per_task.mean()])


def probability_of_improvement(
    scores_x: Sequence[Sequence[float]] | np.ndarray,
    scores_y: Sequence[Sequence[float]] | np.ndarray,
    *,
    num_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, Interval]:
    """Probability that a run of X scores higher than a run of Y on a task, averaged over tasks.

    The estimate is rliable's ``metrics.probability_of_improvement``: per task, the Mann-Whitney
    ``U / (n_x n_y)`` (ties count one half). The interval comes from rliable's
    ``get_interval_estimates``, a stratified bootstrap that resamples the runs of X and of Y
    independently; within it the same statistic is computed in one vectorized step, since
    scipy's per-task Mann-Whitney test would make each resample cost milliseconds.

    Args:
        scores_x: shape ``(n_runs_x, n_tasks)``.
        scores_y: shape ``(n_runs_y, n_tasks)``, the same tasks in the same order.

    Returns:
        ``(probability, (low, high))``.
    """
    from rliable import library, metrics

    _check_bootstrap_args(num_resamples, confidence)
    x = _score_matrix(scores_x, "probability_of_improvement")
    y = _score_matrix(scores_y, "probability_of_improvement")
    if x.shape[1] != y.shape[1]:
        raise ReportError(
            f"probability_of_improvement: X has {x.shape[1]} tasks, Y has {y.shape[1]}"
        )
    with _global_numpy_seed(seed):
        _, intervals = library.get_interval_estimates(
            {"x,y": [x, y]},
            _improvement_probability,
            reps=num_resamples,
            confidence_interval_size=confidence,
        )
    return float(metrics.probability_of_improvement(x, y)), _interval(intervals["x,y"][:, 0])


def performance_profiles(
    score_dict: Mapping[str, Sequence[Sequence[float]] | np.ndarray],
    taus: Sequence[float] | np.ndarray,
    *,
    num_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Score distributions: the fraction of (run, task) scores above each threshold ``tau``.

    rliable's ``create_performance_profile`` with its default run-score distribution.

    Returns:
        name -> ``(profile, ci)``: ``profile`` of shape ``(len(taus),)``, ``ci`` of shape
        ``(2, len(taus))`` (lower and upper bounds).
    """
    from rliable import library

    _check_bootstrap_args(num_resamples, confidence)
    taus = np.asarray(taus, dtype=np.float64)
    out = {}
    for name, scores in score_dict.items():
        x = _score_matrix(scores, "performance_profiles")
        with _global_numpy_seed(seed):
            profiles, cis = library.create_performance_profile(
                {name: x}, taus, reps=num_resamples, confidence_interval_size=confidence
            )
        out[name] = (np.asarray(profiles[name], dtype=np.float64), np.asarray(cis[name]))
    return out
