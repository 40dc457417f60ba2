"""Result analysis of logged training runs: success curves, tables and rliable statistics.

Not part of the training library: nothing in ``ptsl_torchrl``'s modules, objectives or envs
imports it. ``recipes/report.py`` is its command line.

* :mod:`.runs` finds run directories at any depth and reads their ``run_meta.json`` and the CSV
  logs of TorchRL's ``CSVLogger``;
* :mod:`.stats` computes IQM, mean, probability of improvement and performance profiles with
  stratified-bootstrap confidence intervals through rliable (Agarwal et al., NeurIPS 2021);
* :mod:`.summary` turns runs into curves, step summaries, steps to a success threshold, α and
  entropy trajectories and per-panel method comparisons;
* :mod:`.report` writes the figures, ``report.md`` and ``report.json``.

The report follows the reporting of the PTSL paper (Sec. IV-C: training curves with
standard-error bands, Tables I-III of mean ± standard error over seeds) and adds rliable's
aggregates. Every number is labelled with the evaluation protocol it comes from, because
Meta-World protocols give numbers that are not comparable.
"""

from __future__ import annotations

from .report import (
    default_machine,
    format_duration,
    render_markdown,
    report_to_json,
    write_alpha_entropy_plot,
    write_comparison_plots,
    write_report,
    write_success_plot,
)
from .runs import (
    ALPHA_METRIC,
    CONFIG_FILE,
    ELAPSED_METRIC,
    ENTROPY_METRIC,
    OPTIONAL_METRICS,
    PER_TASK_SUCCESS_PREFIX,
    PROTOCOL_LABELS,
    RUN_META_FILE,
    SUCCESS_METRIC,
    GroupKey,
    ReportError,
    Run,
    RunMeta,
    Series,
    find_run_dirs,
    group_runs,
    load_run,
    load_runs,
    read_csv_scalars,
    read_run_meta,
)
from .stats import (
    DEFAULT_RESAMPLES,
    AggregateEstimate,
    aggregate_estimates,
    interquartile_mean,
    performance_profiles,
    probability_of_improvement,
    standard_error,
)
from .summary import (
    DEFAULT_THRESHOLD,
    PROFILE_TAUS,
    TRAIN_CURVE_METRICS,
    Curve,
    GroupReport,
    Improvement,
    MetricCurve,
    PanelComparison,
    Report,
    StepSummary,
    ThresholdSummary,
    build_report,
)

__all__ = [
    "ALPHA_METRIC",
    "CONFIG_FILE",
    "DEFAULT_RESAMPLES",
    "DEFAULT_THRESHOLD",
    "ELAPSED_METRIC",
    "ENTROPY_METRIC",
    "OPTIONAL_METRICS",
    "PER_TASK_SUCCESS_PREFIX",
    "PROFILE_TAUS",
    "PROTOCOL_LABELS",
    "RUN_META_FILE",
    "SUCCESS_METRIC",
    "TRAIN_CURVE_METRICS",
    "AggregateEstimate",
    "Curve",
    "GroupKey",
    "GroupReport",
    "Improvement",
    "MetricCurve",
    "PanelComparison",
    "Report",
    "ReportError",
    "Run",
    "RunMeta",
    "Series",
    "StepSummary",
    "ThresholdSummary",
    "aggregate_estimates",
    "build_report",
    "default_machine",
    "find_run_dirs",
    "format_duration",
    "group_runs",
    "interquartile_mean",
    "load_run",
    "load_runs",
    "performance_profiles",
    "probability_of_improvement",
    "read_csv_scalars",
    "read_run_meta",
    "render_markdown",
    "report_to_json",
    "standard_error",
    "write_alpha_entropy_plot",
    "write_comparison_plots",
    "write_report",
    "write_success_plot",
]
