"""Writing a report: figures (PNG), tables (markdown) and every number (JSON).

:func:`write_report` reads every run under some folders and writes into one output folder:

* ``success_curve.png``: mean success vs env steps per task with ±1 standard-error bands, one
  panel per (benchmark, protocol), one line per method (the PTSL paper's Sec. IV-C curves);
* per (benchmark, protocol) panel, from ``rliable.plot_utils``: ``aggregate_<panel>.png``
  (IQM and mean with their 95 % stratified-bootstrap intervals), ``improvement_<panel>.png``
  (probability of improvement of every pair of methods, with two or more methods) and
  ``profile_<panel>.png`` (performance profiles), all at each method's final step;
* ``alpha_entropy.png``: SAC's temperature α (log scale) and the policy entropy vs env steps
  per task, one line per (benchmark, protocol, method) with its min–max band over seeds; only
  when some run logged ``train/alpha`` or ``train/entropy``;
* ``report.md``: the tables, each number labelled with its evaluation protocol, among them the
  steps to a success threshold per seed (with final success and wall time);
* ``report.json``: the same numbers, machine-readable.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ptsl_torchrl.protocols import PROTOCOL_LABELS, protocol_label

from .runs import ALPHA_METRIC, ELAPSED_METRIC, ENTROPY_METRIC, SUCCESS_METRIC, load_runs
from .stats import DEFAULT_RESAMPLES
from .summary import (
    DEFAULT_THRESHOLD,
    TRAIN_CURVE_METRICS,
    GroupReport,
    MetricCurve,
    PanelComparison,
    Report,
    StepSummary,
    ThresholdSummary,
    build_report,
)

__all__ = [
    "default_machine",
    "format_duration",
    "render_markdown",
    "report_to_json",
    "write_alpha_entropy_plot",
    "write_comparison_plots",
    "write_report",
    "write_success_plot",
]

_CURVE_PNG = "success_curve.png"
_ALPHA_ENTROPY_PNG = "alpha_entropy.png"
#: Key of the α / entropy figure in the paths of :func:`write_report`.
_ALPHA_ENTROPY_KEY = "alpha_entropy"
_TRAIN_METRIC_LABELS = {ALPHA_METRIC: "α (entropy temperature)", ENTROPY_METRIC: "policy entropy"}


def _method_colors(report: Report) -> dict[str, str]:
    # One color per method across every figure of the report.
    methods = sorted({rep.key.method for rep in report.groups})
    return {m: f"C{i % 10}" for i, m in enumerate(methods)}


def _panel_slug(benchmark: str, protocol: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", f"{benchmark}_{protocol}")


def _fmt_step_tick(x: float, _pos: int | None = None) -> str:
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if x else "0"


def write_success_plot(report: Report, path: str | Path) -> Path:
    """Plots mean success vs env steps per task with standard-error bands (paper Sec. IV-C).

    One panel per (benchmark, protocol), titled with the protocol label; one line per method,
    with a ±1 standard-error band when the method has more than one seed.

    Returns:
        The written PNG path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    panels = report.panels()
    colors = _method_colors(report)
    fig = Figure(figsize=(5.5 * len(panels), 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, ((benchmark, protocol), reps) in zip(axes, panels.items(), strict=True):
        for rep in reps:
            c, color = rep.curve, colors[rep.key.method]
            label = f"{rep.key.method} (n={len(rep.runs)})"
            ax.plot(c.steps, c.mean, marker="o", markersize=3, color=color, label=label)
            if len(rep.runs) > 1:
                ax.fill_between(c.steps, c.mean - c.sem, c.mean + c.sem, color=color, alpha=0.2)
        title = textwrap.fill(f"{benchmark}, {protocol_label(protocol)}", width=70)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("environment steps per task")
        ax.set_ylabel("mean success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.xaxis.set_major_formatter(FuncFormatter(_fmt_step_tick))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle("Mean success ± standard error over seeds", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path


def _group_label(rep: GroupReport, n: int) -> str:
    # a custom protocol's settings are in the report's tables; the legend only names it custom
    protocol = rep.key.protocol if rep.key.protocol in PROTOCOL_LABELS else "custom"
    return f"{rep.key.method}, {rep.key.benchmark}, {protocol} (n={n})"


def write_alpha_entropy_plot(report: Report, path: str | Path) -> Path | None:
    """Plots SAC's temperature α and the policy entropy vs env steps per task.

    Two panels, α on a log scale (linear if some value is not positive) and entropy; one line
    per (benchmark, protocol, method) group, the mean over the seeds that logged the metric,
    with a min–max band over them when there are several.

    Returns:
        The written PNG path, or ``None`` (nothing written) when no run logged either metric.
    """
    if not any(rep.train_curves for rep in report.groups):
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(11.0, 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(TRAIN_CURVE_METRICS), squeeze=False)[0]
    # fixed margins: a layout engine gives up (with a warning) on long legends in small axes
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.13, top=0.86, wspace=0.25)
    linestyles = ("-", "--", ":", "-.")
    for ax, metric in zip(axes, TRAIN_CURVE_METRICS, strict=True):
        positive = True
        for i, rep in enumerate(report.groups):
            mc = rep.train_curves.get(metric)
            if mc is None:
                continue
            color, ls = f"C{i % 10}", linestyles[(i // 10) % len(linestyles)]
            ax.plot(
                mc.steps,
                mc.mean,
                color=color,
                linestyle=ls,
                marker="o" if mc.steps.size == 1 else None,  # a single point has no line
                label=_group_label(rep, len(mc.seeds)),
            )
            if len(mc.seeds) > 1:
                ax.fill_between(mc.steps, mc.low, mc.high, color=color, alpha=0.2)
            positive = positive and bool((mc.low > 0).all())
        if metric == ALPHA_METRIC and positive and ax.lines:
            ax.set_yscale("log")
        ax.set_title(f"{_TRAIN_METRIC_LABELS[metric]} ({metric})", fontsize=9)
        ax.set_xlabel("environment steps per task")
        ax.set_ylabel(_TRAIN_METRIC_LABELS[metric])
        ax.xaxis.set_major_formatter(FuncFormatter(_fmt_step_tick))
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle("Mean over seeds, min–max band", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path


def _comparison_title(comp: PanelComparison) -> str:
    return f"{comp.benchmark}, {comp.protocol_label}\nfinal step, scores over {comp.scores_over}"


def write_comparison_plots(report: Report, out_dir: str | Path) -> dict[str, Path]:
    """Writes rliable's figures of every (benchmark, protocol) panel into ``out_dir``.

    ``aggregate_<panel>.png`` (``plot_interval_estimates``: IQM and mean with their intervals),
    ``improvement_<panel>.png`` (``plot_probability_of_improvement``, only with two or more
    methods) and ``profile_<panel>.png`` (``plot_performance_profiles``).

    Returns:
        ``"<kind>:<panel>"`` -> written PNG path, ``kind`` one of ``aggregate``,
        ``improvement``, ``profile``.
    """
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from rliable import plot_utils

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = _method_colors(report)
    groups = {(r.key.benchmark, r.key.protocol, r.key.method): r for r in report.groups}
    written: dict[str, Path] = {}
    for comp in report.comparisons:
        slug = _panel_slug(comp.benchmark, comp.protocol)
        reps = [groups[(comp.benchmark, comp.protocol, m)] for m in comp.methods]
        labels = {r.key.method: f"{r.key.method} (n={len(r.runs)})" for r in reps}

        # Each group's own final scores: (seed, task) where per-task success was logged.
        overs = {r.final.scores_over for r in reps}
        starred = {r.key.method for r in reps if len(overs) > 1 and r.final.scores_over == "seed"}
        bars = {m: labels[m] + (" *" if m in starred else "") for m in comp.methods}
        title = f"{comp.benchmark}, {comp.protocol_label}\nfinal step, scores over " + (
            overs.pop() if len(overs) == 1 else "seed x task (* over per-seed means)"
        )
        # plot_interval_estimates makes its own pyplot figure; it is closed once saved.
        height = 0.5 * len(reps)
        fig, axes = plot_utils.plot_interval_estimates(
            {bars[r.key.method]: [r.final.iqm, r.final.mean] for r in reps},
            {
                # [2 (low, high), 2 (IQM, mean)]
                bars[r.key.method]: np.array([r.final.iqm_ci, r.final.mean_ci]).T
                for r in reps
            },
            metric_names=["IQM", "Mean"],
            algorithms=[bars[m] for m in comp.methods],
            colors={bars[m]: colors[m] for m in comp.methods},
            xlabel="success rate",
            subfigure_width=3.6,
            row_height=0.5,
            xlabel_y_coordinate=-0.5 / height,
        )
        try:
            for ax in axes:
                ax.set_xlim(-0.02, 1.02)
                ax.set_xticks([0.0, 0.25, 0.5, 0.75, 1.0])
                ax.tick_params(axis="x", labelsize="large")
                ax.tick_params(axis="y", labelsize="large")
                ax.title.set_fontsize("x-large")
            fig.texts[-1].set_fontsize("x-large")  # the x label
            fig.suptitle(title, fontsize=10, y=1.0 + 0.55 / height)
            path = out_dir / f"aggregate_{slug}.png"
            fig.savefig(path, dpi=150, bbox_inches="tight")
            written[f"aggregate:{slug}"] = path
        finally:
            plt.close(fig)

        if comp.improvements:
            fig_height = 0.6 + 0.5 * len(comp.improvements)
            fig = Figure(figsize=(5.5, fig_height))
            FigureCanvasAgg(fig)
            ax = fig.add_subplot()
            plot_utils.plot_probability_of_improvement(
                {f"{i.x},{i.y}": i.probability for i in comp.improvements},
                {f"{i.x},{i.y}": np.array(i.ci) for i in comp.improvements},
                ax=ax,
                colors=[colors[i.x] for i in comp.improvements],
                xticks=[0.0, 0.25, 0.5, 0.75, 1.0],
                left_ylabel="method X",
                right_ylabel="method Y",
                ticklabelsize="medium",
                labelsize="medium",
            )
            ax.set_xlim(-0.02, 1.02)
            fig.suptitle(_comparison_title(comp), fontsize=9, y=1.0 + 0.5 / fig_height)
            path = out_dir / f"improvement_{slug}.png"
            fig.savefig(path, dpi=150, bbox_inches="tight")
            written[f"improvement:{slug}"] = path

        fig = Figure(figsize=(5.5, 4.0))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        plot_utils.plot_performance_profiles(
            {labels[m]: comp.profiles[m][0] for m in comp.methods},
            comp.profile_taus,
            performance_profile_cis={labels[m]: comp.profiles[m][1] for m in comp.methods},
            ax=ax,
            colors={labels[m]: colors[m] for m in comp.methods},
            xlabel=r"success rate $\tau$",
            ylabel=r"fraction of scores $> \tau$",
            labelsize="medium",
            ticklabelsize="medium",
            legend=True,
            legendsize="small",
        )
        fig.suptitle(_comparison_title(comp), fontsize=9)
        path = out_dir / f"profile_{slug}.png"
        fig.savefig(path, dpi=150, bbox_inches="tight")
        written[f"profile:{slug}"] = path
    return written


def _cell(text: str) -> str:
    # A "|" (e.g. in a shell command) would end a markdown table cell, even inside backticks.
    return text.replace("|", "\\|").replace("\n", " ")


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def _fmt_ci(x: float | None, ci: tuple[float, float] | None) -> str:
    if x is None or ci is None:
        return "–"
    return f"{x:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


def _fmt_mean_sem(mean: float | None, sem: float | None) -> str:
    if mean is None:
        return "–"
    return f"{mean:.3f} ± {sem:.3f}" if sem is not None else f"{mean:.3f} (1 seed, no s.e.)"


def _fmt_steps(steps: Sequence[int]) -> str:
    lo, hi = min(steps), max(steps)
    return f"{lo}" if lo == hi else f"{lo}–{hi}"


def format_duration(seconds: float | None) -> str:
    """A wall time for a table: ``"42 s"``, ``"12.3 min"``, ``"2.5 h"``; ``"–"`` for ``None``."""
    if seconds is None:
        return "–"
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _fmt_first_step(step: int | None) -> str:
    return "not reached" if step is None else str(step)


def _per_seed(seeds: Sequence[int], cells: Sequence[str]) -> str:
    return ", ".join(f"s{seed}: {cell}" for seed, cell in zip(seeds, cells, strict=True))


def render_markdown(
    report: Report,
    *,
    command: str,
    report_commit: str,
    machine: str,
    figures: dict[str, Path] | None = None,
) -> str:
    """Renders the report as markdown.

    Keyword Args:
        command: the command line that produced the report.
        report_commit: commit of the code that produced the report.
        machine: description of the machine that produced the report.
        figures: what :func:`write_comparison_plots` wrote, and ``"alpha_entropy"`` when
            :func:`write_alpha_entropy_plot` wrote its figure, linked by file name (the markdown
            file is expected next to them).
    """
    figures = figures or {}
    runs = report.runs
    run_commits = sorted({r.meta.commit for r in runs})
    run_machines = sorted({r.meta.machine for r in runs})
    ci_pct = f"{report.confidence * 100:g} %"
    lines = [
        "# Results report",
        "",
        f"- Report made at commit `{report_commit}` with: `{command}`",
        f"- Report machine: {machine}",
        f"- Runs: {len(runs)}, made at commit(s) {', '.join(f'`{c}`' for c in run_commits)} "
        f"on {'; '.join(run_machines)}",
        "- Steps are environment steps **per task**. Success is the evaluation success rate "
        f"(`{SUCCESS_METRIC}`), averaged over the benchmark's tasks.",
        f"- Intervals: {ci_pct} percentile stratified bootstrap over seeds (rliable), "
        f"{report.num_resamples} resamples, seed {report.bootstrap_seed}.",
        "",
        f"![mean success vs steps per task]({_CURVE_PNG})",
        "",
    ]
    warnings = [w for rep in report.groups for w in rep.warnings]
    if warnings:
        lines += ["**Warnings**", "", *[f"- {w}" for w in warnings], ""]

    lines += [
        "## Success at chosen steps",
        "",
        "Mean ± standard error over seeds (`std(ddof=1)/sqrt(n)`) of each seed's mean success. "
        "Mean and IQM (interquartile mean, the 25 % trimmed mean) with their "
        f"{ci_pct} intervals are over all (seed, task) scores when per-task success was logged "
        "(*scores over* = `seed x task`), else over the per-seed mean success (`seed`). "
        "*Step used*: for each seed, the largest logged step ≤ the asked step (a range when "
        "seeds differ); *seed … stopped earlier* marks seeds whose logs end before the asked "
        "step, whose last value is used. – : some seed has no logged step that early.",
        "",
        "| benchmark | protocol | method | seeds | step asked | step used | success "
        f"(mean ± s.e.) | mean [{ci_pct} CI] | IQM [{ci_pct} CI] | scores over |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for rep in report.groups:
        for s in rep.at_steps:
            asked = "final (last common)" if s.requested_step is None else str(s.requested_step)
            used = "–"
            if s.available:
                used = _fmt_steps(s.steps_used)
                if s.stopped_before:
                    which = ", ".join(map(str, s.stopped_before))
                    plural = "s" if len(s.stopped_before) > 1 else ""
                    used += f" (seed{plural} {which} stopped earlier)"
            lines.append(
                f"| {rep.key.benchmark} | {rep.protocol_label} | {rep.key.method} "
                f"| {len(rep.runs)} | {asked} | {used} | {_fmt_mean_sem(s.mean, s.sem)} "
                f"| {_fmt_ci(s.mean, s.mean_ci)} | {_fmt_ci(s.iqm, s.iqm_ci)} "
                f"| {s.scores_over or '–'} |"
            )
    lines.append("")
    lines += _threshold_lines(report)
    lines += _train_metric_lines(report, figures)

    comparisons = {(c.benchmark, c.protocol): c for c in report.comparisons}
    for (benchmark, protocol), reps in report.panels().items():
        label = f"{benchmark}, {protocol_label(protocol)}"
        lines += _comparison_lines(comparisons[(benchmark, protocol)], label, figures, ci_pct)
        lines += _per_task_lines(reps, label)
        lines += _per_seed_lines(reps, label)

    thr = f"{report.threshold:g}"
    lines += [
        "## Runs",
        "",
        f"*Final success*: the run's last logged `{SUCCESS_METRIC}`; *first step ≥ {thr}*: its "
        f"first eval step with success ≥ {thr}; *wall time*: its last `{ELAPSED_METRIC}` "
        "(accumulated over resumes; – : not logged).",
        "",
        "| benchmark | protocol | method | seed | run | last step | final success "
        f"| first step ≥ {thr} | wall time | commit | machine | command |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for rep in report.groups:
        for run in rep.runs:
            m = run.meta
            lines.append(
                f"| {m.benchmark} | {m.protocol_label} | {m.method} | {m.seed} "
                f"| {_cell(m.run_name)} | {run.success.last_step} | {_fmt(run.final_success)} "
                f"| {_fmt_first_step(run.first_step_reaching(report.threshold))} "
                f"| {format_duration(run.wall_time_s)} "
                f"| `{_cell(m.commit)}` | {_cell(m.machine)} | `{_cell(m.command)}` |"
            )
    lines.append("")
    return "\n".join(lines)


def _threshold_lines(report: Report) -> list[str]:
    thr = f"{report.threshold:g}"
    lines = [
        f"## Steps to success ≥ {thr}",
        "",
        f"Per seed (`s<seed>`): the first eval step (env steps per task) at which "
        f"`{SUCCESS_METRIC}` ≥ {thr} (*not reached*: never), the success at the seed's last "
        "eval step (that step in parentheses), and the training wall time (– : not logged).",
        "",
        "| method | benchmark | protocol | seeds reaching / seeds | first step ≥ "
        f"{thr} | final success (step) | wall time |",
        "|---|---|---|---|---|---|---|",
    ]
    for rep in report.groups:
        t = rep.to_threshold
        first = _per_seed(t.seeds, [_fmt_first_step(s) for s in t.first_steps])
        final = _per_seed(
            t.seeds, [f"{v:.3f} ({s})" for v, s in zip(t.final_success, t.final_steps, strict=True)]
        )
        wall = _per_seed(t.seeds, [format_duration(w) for w in t.wall_time_s])
        lines.append(
            f"| {rep.key.method} | {rep.key.benchmark} | {rep.protocol_label} "
            f"| {t.reached} / {len(t.seeds)} | {first} | {final} | {wall} |"
        )
    lines.append("")
    return lines


def _fmt_final_metric(mc: MetricCurve | None) -> str:
    if mc is None:
        return "–"
    lo, hi = min(mc.final_per_seed), max(mc.final_per_seed)
    spread = "" if len(mc.seeds) == 1 else f" [{lo:.3g}, {hi:.3g}]"
    return f"{mc.final_mean:.3g}{spread} (n={len(mc.seeds)}, step {_fmt_steps(mc.final_steps)})"


def _train_metric_lines(report: Report, figures: dict[str, Path]) -> list[str]:
    reps = [rep for rep in report.groups if rep.train_curves]
    if not reps:
        return []
    lines = [
        "## Entropy temperature α and policy entropy",
        "",
        f"`{ALPHA_METRIC}` and `{ENTROPY_METRIC}` (means over each logging interval's updates): "
        "the final value is the mean over seeds of each seed's last logged value, with the "
        "[min, max] over seeds and the seeds' last steps.",
        "",
    ]
    path = figures.get(_ALPHA_ENTROPY_KEY)
    if path is not None:
        lines += [f"![α and policy entropy vs steps per task]({path.name})", ""]
    lines += [
        "| benchmark | protocol | method | final α | final entropy |",
        "|---|---|---|---|---|",
    ]
    for rep in reps:
        lines.append(
            f"| {rep.key.benchmark} | {rep.protocol_label} | {rep.key.method} "
            f"| {_fmt_final_metric(rep.train_curves.get(ALPHA_METRIC))} "
            f"| {_fmt_final_metric(rep.train_curves.get(ENTROPY_METRIC))} |"
        )
    lines.append("")
    return lines


def _comparison_lines(
    comp: PanelComparison, label: str, figures: dict[str, Path], ci_pct: str
) -> list[str]:
    slug = _panel_slug(comp.benchmark, comp.protocol)
    steps = "; ".join(f"{m} {_fmt_steps(s)}" for m, s in comp.steps_used.items())
    lines = [
        f"## Methods compared at the final step — {label}",
        "",
        f"Each method at its final step (step used: {steps}); scores over `{comp.scores_over}`. "
        f"Figures from rliable: IQM and mean with {ci_pct} intervals, probability of "
        "improvement, and performance profiles (fraction of scores above each success "
        "threshold τ).",
        "",
    ]
    for kind, alt in (
        ("aggregate", "IQM and mean"),
        ("improvement", "probability of improvement"),
        ("profile", "performance profiles"),
    ):
        path = figures.get(f"{kind}:{slug}")
        if path is not None:
            lines += [f"![{alt}, {label}]({path.name})", ""]
    if comp.improvements:
        lines += [
            f"`P(X > Y)`: probability that a run of X beats a run of Y on a task, averaged over "
            f"tasks (Mann-Whitney; ties count ½), {ci_pct} interval from an independent "
            "stratified bootstrap of both methods' seeds.",
            "",
            f"| X | Y | P(X > Y) [{ci_pct} CI] |",
            "|---|---|---|",
        ]
        for i in comp.improvements:
            lines.append(f"| {i.x} | {i.y} | {_fmt_ci(i.probability, i.ci)} |")
    else:
        lines.append("One method only: no probability of improvement.")
    lines.append("")
    return lines


def _per_task_lines(reps: Sequence[GroupReport], label: str) -> list[str]:
    with_tasks = [r for r in reps if r.final.per_task is not None]
    lines = [f"## Per-task success at the final step — {label}"]
    if with_tasks:
        header = " | ".join(
            f"{r.key.method} (n={len(r.runs)}, step {_fmt_steps(r.final.steps_used)})"
            for r in with_tasks
        )
        lines += [
            "",
            f"Mean ± standard error over seeds; {label}.",
            "",
            f"| task | {header} |",
            "|---|" + "---|" * len(with_tasks),
        ]
        for task in with_tasks[0].task_names:
            cells = " | ".join(_fmt_mean_sem(*r.final.task_mean_sem(task)) for r in with_tasks)
            lines.append(f"| {task} | {cells} |")
        cells = " | ".join(_fmt_mean_sem(r.final.mean, r.final.sem) for r in with_tasks)
        lines.append(f"| **mean success** | {cells} |")
    no_tasks = [r.key.method for r in reps if r.final.per_task is None]
    if no_tasks:
        lines += ["", f"No per-task success logged for: {', '.join(no_tasks)}."]
    lines.append("")
    return lines


def _per_seed_lines(reps: Sequence[GroupReport], label: str) -> list[str]:
    lines = [
        f"## Per-seed success at the final step — {label}",
        "",
        f"One column per run; {label}.",
        "",
    ]
    cols = [(r, i) for r in reps for i in range(len(r.runs))]
    header = " | ".join(
        f"{r.key.method} s{r.runs[i].meta.seed} (step {r.final.steps_used[i]})" for r, i in cols
    )
    lines += [f"| task | {header} |", "|---|" + "---|" * len(cols)]
    for task in reps[0].task_names:
        cells = " | ".join(
            _fmt(r.final.per_task[task][i]) if r.final.per_task is not None else "–"
            for r, i in cols
        )
        lines.append(f"| {task} | {cells} |")
    cells = " | ".join(_fmt(r.final.per_seed[i]) for r, i in cols)
    lines += [f"| **mean success** | {cells} |", ""]
    return lines


def _list(ci: tuple[float, float] | None) -> list[float] | None:
    return list(ci) if ci is not None else None


def _summary_json(s: StepSummary) -> dict[str, Any]:
    out: dict[str, Any] = {
        "requested_step": s.requested_step,
        "available": s.available,
        "stopped_before": list(s.stopped_before),
        "steps_used": list(s.steps_used),
        "per_seed": list(s.per_seed),
        "mean": s.mean,
        "sem": s.sem,
        "mean_ci": _list(s.mean_ci),
        "iqm": s.iqm,
        "iqm_ci": _list(s.iqm_ci),
        "scores_over": s.scores_over,
        "per_task": None,
    }
    if s.per_task is not None:
        out["per_task"] = {}
        for task, vals in s.per_task.items():
            mean, sem = s.task_mean_sem(task)
            out["per_task"][task] = {"per_seed": list(vals), "mean": mean, "sem": sem}
    return out


def _comparison_json(c: PanelComparison) -> dict[str, Any]:
    return {
        "benchmark": c.benchmark,
        "protocol": c.protocol,
        "protocol_label": c.protocol_label,
        "at": "final step of each method",
        "methods": list(c.methods),
        "steps_used": {m: list(s) for m, s in c.steps_used.items()},
        "scores_over": c.scores_over,
        "probability_of_improvement": [
            {"x": i.x, "y": i.y, "probability": i.probability, "ci": list(i.ci)}
            for i in c.improvements
        ],
        "performance_profile": {
            "taus": c.profile_taus.tolist(),
            "methods": {
                m: {
                    "fraction_above": prof.tolist(),
                    "ci_low": ci[0].tolist(),
                    "ci_high": ci[1].tolist(),
                }
                for m, (prof, ci) in c.profiles.items()
            },
        },
    }


def _nan_to_none(x: np.ndarray) -> list[float | None]:
    return [None if math.isnan(v) else float(v) for v in x.tolist()]


def _threshold_json(t: ThresholdSummary) -> dict[str, Any]:
    return {
        "threshold": t.threshold,
        "seeds": list(t.seeds),
        "reached": t.reached,
        "first_step": list(t.first_steps),
        "final_step": list(t.final_steps),
        "final_success": list(t.final_success),
        "wall_time_s": list(t.wall_time_s),
    }


def _metric_curve_json(mc: MetricCurve) -> dict[str, Any]:
    return {
        "seeds": list(mc.seeds),
        "final_mean": mc.final_mean,
        "final_per_seed": list(mc.final_per_seed),
        "final_steps": list(mc.final_steps),
        "steps": mc.steps.tolist(),
        "mean": mc.mean.tolist(),
        "min": mc.low.tolist(),
        "max": mc.high.tolist(),
    }


def report_to_json(
    report: Report, *, command: str, report_commit: str, machine: str
) -> dict[str, Any]:
    """The report's numbers as a JSON-serializable dict (``nan`` becomes ``None``)."""
    from importlib import metadata

    return {
        "command": command,
        "report_commit": report_commit,
        "machine": machine,
        "success_metric": SUCCESS_METRIC,
        "step_unit": "environment steps per task",
        "sem": "std(ddof=1) / sqrt(n_seeds) of per-seed mean success",
        "iqm": "25% trimmed mean over the scores (scores_over: seed x task, or per-seed means)",
        "threshold": report.threshold,
        "first_step": f"first eval step with {SUCCESS_METRIC} >= threshold; null: not reached",
        "wall_time": f"last {ELAPSED_METRIC} in seconds; null: not logged",
        "train_metrics": "per seed interpolated onto the union of logged steps in the range all "
        "seeds cover; mean, min and max over the seeds that logged the metric",
        "bootstrap": {
            "kind": "percentile stratified bootstrap over seeds",
            "library": f"rliable {metadata.version('rliable')}",
            "num_resamples": report.num_resamples,
            "seed": report.bootstrap_seed,
            "confidence": report.confidence,
        },
        "groups": [
            {
                "benchmark": rep.key.benchmark,
                "protocol": rep.key.protocol,
                "protocol_label": rep.protocol_label,
                "method": rep.key.method,
                "seeds": list(rep.seeds),
                "task_names": list(rep.task_names),
                "runs": [
                    {
                        "run_name": r.meta.run_name,
                        "seed": r.meta.seed,
                        "path": _display_path(r.path),
                        "config": _display_path(r.config) if r.config is not None else None,
                        "commit": r.meta.commit,
                        "command": r.meta.command,
                        "machine": r.meta.machine,
                        "final_step": r.success.last_step,
                        "final_success": r.final_success,
                        "first_step_at_threshold": r.first_step_reaching(report.threshold),
                        "wall_time_s": r.wall_time_s,
                    }
                    for r in rep.runs
                ],
                "curve": {
                    "steps": rep.curve.steps.tolist(),
                    "mean": _nan_to_none(rep.curve.mean),
                    "sem": _nan_to_none(rep.curve.sem),
                },
                "final": _summary_json(rep.final),
                "at_steps": [_summary_json(s) for s in rep.at_steps],
                "to_threshold": _threshold_json(rep.to_threshold),
                "train_metrics": {
                    metric: _metric_curve_json(mc) for metric, mc in rep.train_curves.items()
                },
                "warnings": list(rep.warnings),
            }
            for rep in report.groups
        ],
        "comparisons": [_comparison_json(c) for c in report.comparisons],
    }


def default_machine() -> str:
    """A one-line description of this machine: host, OS, CPU model and count."""
    cpu = platform.processor() or platform.machine()
    try:  # Linux: platform.processor() is often empty or just the architecture
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()} ({platform.platform()}, {os.cpu_count()} x {cpu})"


def write_report(
    roots: Sequence[str | Path],
    out_dir: str | Path,
    *,
    steps: Sequence[int | None] = (None,),
    command: str,
    report_commit: str,
    machine: str | None = None,
    num_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = 0,
    threshold: float = DEFAULT_THRESHOLD,
) -> dict[str, Path]:
    """Reads every run at any depth under ``roots`` and writes the report into ``out_dir``.

    Args:
        roots: folders searched recursively for run directories (a sweep folder works).
        out_dir: output folder (created).

    Keyword Args:
        steps: see :func:`.summary.build_report`.
        command: the command line that produced the report, printed in its header.
        report_commit: commit of the code that produced the report.
        machine: description of this machine; defaults to :func:`default_machine`.
        num_resamples: bootstrap resamples of every confidence interval.
        bootstrap_seed: seed of the bootstrap.
        threshold: success rate of the steps-to-threshold columns and table.

    Returns:
        ``{"png": ..., "markdown": ..., "json": ..., "<kind>:<panel>": ...}`` paths, the
        ``<kind>:<panel>`` ones from :func:`write_comparison_plots`, plus ``"alpha_entropy"``
        when :func:`write_alpha_entropy_plot` wrote its figure.

    Raises:
        ReportError: on any bad or inconsistent input (nothing is written then).
    """
    machine = machine if machine is not None else default_machine()
    report = build_report(
        load_runs(roots),
        steps=steps,
        num_resamples=num_resamples,
        bootstrap_seed=bootstrap_seed,
        threshold=threshold,
    )
    header = {"command": command, "report_commit": report_commit, "machine": machine}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = write_success_plot(report, out_dir / _CURVE_PNG)
    figures: dict[str, Path] = write_comparison_plots(report, out_dir)
    alpha_entropy = write_alpha_entropy_plot(report, out_dir / _ALPHA_ENTROPY_PNG)
    if alpha_entropy is not None:
        figures[_ALPHA_ENTROPY_KEY] = alpha_entropy
    md = out_dir / "report.md"
    md.write_text(render_markdown(report, figures=figures, **header))
    js = out_dir / "report.json"
    js.write_text(json.dumps(report_to_json(report, **header), indent=2) + "\n")
    return {"png": png, "markdown": md, "json": js, **figures}


def _display_path(path: Path) -> str:
    """``path`` relative to the working directory when below it (no machine-specific prefix)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
