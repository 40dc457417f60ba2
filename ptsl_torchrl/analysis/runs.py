"""Reading training runs: their ``run_meta.json``, ``config.yaml`` and CSV logs.

A *run directory* is the output folder of one training run (``recipes/train.py``). It holds

* ``run_meta.json``: who ran what (method, benchmark, protocol, seed, task names, commit,
  command, machine);
* ``config.yaml``: the run's full resolved config (recorded, not parsed);
* ``csv/<run_name>/scalars/<metric>.csv``: the scalars written by TorchRL's ``CSVLogger``, which
  every run writes whatever other logger it has. One ``step,value`` line per entry and no header;
  a ``/`` in the metric name becomes a sub-folder (``eval/success_rate/reach-v3.csv``).

Besides the success metrics, a run may log the optional metrics of :data:`OPTIONAL_METRICS`
(SAC's temperature ``train/alpha``, the policy entropy ``train/entropy`` and the training loop's
wall time ``time/elapsed_s``); they are kept in :attr:`Run.scalars` when present, and a run
without them loads all the same.

The step of every metric is the number of environment steps *per task*, the x axis of the
paper's training curves. Run directories can sit at any depth below the folders given to
:func:`find_run_dirs`, so one call covers a whole sweep folder.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from omegaconf import OmegaConf

from ptsl_torchrl.protocols import (
    NAMED_PROTOCOLS,
    PROTOCOL_LABELS,
    is_protocol,
    protocol_label,
    protocol_of,
)

__all__ = [
    "ALPHA_METRIC",
    "CONFIG_FILE",
    "ELAPSED_METRIC",
    "ENTROPY_METRIC",
    "OPTIONAL_METRICS",
    "PER_TASK_SUCCESS_PREFIX",
    "PROTOCOL_LABELS",
    "RUN_META_FILE",
    "SUCCESS_METRIC",
    "GroupKey",
    "ReportError",
    "Run",
    "RunMeta",
    "Series",
    "find_run_dirs",
    "group_runs",
    "load_run",
    "load_runs",
    "read_csv_scalars",
    "read_run_meta",
]

#: Mean evaluation success over the benchmark's tasks (a value in ``[0, 1]``).
SUCCESS_METRIC = "eval/success_rate"
#: Per-task evaluation success is logged as ``f"{PER_TASK_SUCCESS_PREFIX}{task_name}"``.
PER_TASK_SUCCESS_PREFIX = SUCCESS_METRIC + "/"
#: SAC's entropy temperature, mean over the updates of a logging interval (and over tasks).
ALPHA_METRIC = "train/alpha"
#: The policy's entropy estimate (mean ``-log pi(a|s)`` of the sampled actions) of SAC's loss.
ENTROPY_METRIC = "train/entropy"
#: Wall time of the training loop in seconds, accumulated over resumes.
ELAPSED_METRIC = "time/elapsed_s"
#: Metrics read into :attr:`Run.scalars` when a run logged them; none of them is required.
OPTIONAL_METRICS = (ALPHA_METRIC, ENTROPY_METRIC, ELAPSED_METRIC)

#: Slack of the success-threshold comparison, so that a mean of per-task rates that should be
#: exactly the threshold (e.g. 9 of 10 tasks for 0.9) is not missed by a rounding error.
_THRESHOLD_SLACK = 1e-9


RUN_META_FILE = "run_meta.json"
CONFIG_FILE = "config.yaml"
_REQUIRED_META = ("run_name", "method", "benchmark", "protocol", "seed", "task_names")


class ReportError(ValueError):
    """Bad or inconsistent input to the report (missing runs, metrics, mismatched tasks)."""


@dataclass(frozen=True)
class Series:
    """One logged scalar: strictly increasing integer steps and their values.

    Attributes:
        steps: ``int64`` array of shape ``(N,)``, sorted, without duplicates.
        values: ``float64`` array of shape ``(N,)``.
    """

    steps: np.ndarray
    values: np.ndarray

    @classmethod
    def from_pairs(cls, pairs: Iterable[tuple[int, float]]) -> Series:
        """Builds a series from ``(step, value)`` pairs in logging order.

        A step logged twice (a resumed run appends to its logs) keeps its last value.
        """
        by_step: dict[int, float] = {}
        for step, value in pairs:
            by_step[int(step)] = float(value)
        steps = np.array(sorted(by_step), dtype=np.int64)
        values = np.array([by_step[s] for s in steps.tolist()], dtype=np.float64)
        return cls(steps=steps, values=values)

    @property
    def last_step(self) -> int:
        """The last logged step (``-1`` for an empty series)."""
        return int(self.steps[-1]) if self.steps.size else -1

    def at_or_before(self, step: int) -> tuple[int, float] | None:
        """The entry at the largest logged step ``<= step``, or ``None`` if there is none."""
        idx = int(np.searchsorted(self.steps, step, side="right")) - 1
        if idx < 0:
            return None
        return int(self.steps[idx]), float(self.values[idx])

    def exactly_at(self, step: int) -> float | None:
        """The value logged at ``step``, or ``None`` if that step was not logged."""
        idx = int(np.searchsorted(self.steps, step, side="left"))
        if idx < self.steps.size and int(self.steps[idx]) == step:
            return float(self.values[idx])
        return None


@dataclass(frozen=True)
class RunMeta:
    """The content of a run's ``run_meta.json`` that the report uses."""

    run_name: str
    method: str
    benchmark: str
    protocol: str
    seed: int
    task_names: tuple[str, ...]
    commit: str = "unknown"
    command: str = "unknown"
    machine: str = "unknown"

    @property
    def protocol_label(self) -> str:
        """Human-readable protocol label (see :func:`~ptsl_torchrl.protocols.protocol_label`)."""
        return protocol_label(self.protocol)


@dataclass(frozen=True)
class Run:
    """One loaded run.

    Attributes:
        path: the run directory.
        meta: its ``run_meta.json``.
        config: its ``config.yaml``, ``None`` when the run has none.
        success: the :data:`SUCCESS_METRIC` series.
        task_success: per-task success series keyed by task name, in ``meta.task_names`` order;
            empty when the run logged no per-task success.
        scalars: the :data:`OPTIONAL_METRICS` the run logged (non-empty series only), keyed by
            metric name.
    """

    path: Path
    meta: RunMeta
    config: Path | None
    success: Series
    task_success: Mapping[str, Series]
    scalars: Mapping[str, Series] = dataclasses.field(default_factory=dict)

    @property
    def final_success(self) -> float:
        """The last logged :data:`SUCCESS_METRIC` value."""
        return float(self.success.values[-1])

    @property
    def wall_time_s(self) -> float | None:
        """The last logged :data:`ELAPSED_METRIC` (seconds), ``None`` when not logged."""
        series = self.scalars.get(ELAPSED_METRIC)
        return float(series.values[-1]) if series is not None else None

    def first_step_reaching(self, threshold: float) -> int | None:
        """The first eval step whose :data:`SUCCESS_METRIC` is ``>= threshold``.

        The comparison allows a rounding slack of ``1e-9``: a mean over tasks such as
        ``0.3 * 3`` counts as reaching ``0.9``.

        Returns:
            The step, or ``None`` when no logged eval reached the threshold.
        """
        hits = np.flatnonzero(self.success.values >= threshold - _THRESHOLD_SLACK)
        return int(self.success.steps[hits[0]]) if hits.size else None


class GroupKey(NamedTuple):
    """Runs that are seeds of one experiment share this key."""

    benchmark: str
    protocol: str
    method: str


def find_run_dirs(roots: Sequence[str | Path]) -> list[Path]:
    """Finds every run directory (a folder holding ``run_meta.json``) at any depth under ``roots``.

    Args:
        roots: folders to search recursively (a sweep folder with nested run directories, a
            folder of runs, or a run directory itself).

    Returns:
        Sorted, de-duplicated run directories.

    Raises:
        ReportError: a root does not exist or no run directory was found.
    """
    if not roots:
        raise ReportError("no root folder given")
    found: set[Path] = set()
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            raise ReportError(f"root folder {str(root)!r} does not exist or is not a folder")
        found.update(meta.parent.resolve() for meta in root.rglob(RUN_META_FILE))
    if not found:
        raise ReportError(
            f"no run found: no {RUN_META_FILE} under {', '.join(repr(str(r)) for r in roots)}"
        )
    return sorted(found)


def read_run_meta(run_dir: str | Path) -> RunMeta:
    """Reads and checks ``<run_dir>/run_meta.json``.

    Raises:
        ReportError: the file is missing, not JSON, lacks a required key, or has a bad value
            (``protocol`` must be a named protocol or a custom one, see
            :mod:`ptsl_torchrl.protocols`).
    """
    path = Path(run_dir) / RUN_META_FILE
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise ReportError(f"{path}: file not found") from None
    except json.JSONDecodeError as err:
        raise ReportError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(raw, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    missing = [k for k in _REQUIRED_META if k not in raw]
    if missing:
        raise ReportError(f"{path}: missing key(s) {missing}; required: {list(_REQUIRED_META)}")
    for key in ("run_name", "method", "benchmark"):
        if not isinstance(raw[key], str) or not raw[key]:
            raise ReportError(f"{path}: {key!r} must be a non-empty string, got {raw[key]!r}")
    if not is_protocol(raw["protocol"]):
        raise ReportError(
            f"{path}: unknown protocol {raw['protocol']!r}; allowed: {sorted(PROTOCOL_LABELS)} "
            "or 'custom: <settings>'"
        )
    # bool is an int subclass, and `"seed": true` is surely a mistake.
    if not isinstance(raw["seed"], int) or isinstance(raw["seed"], bool):
        raise ReportError(f"{path}: 'seed' must be an integer, got {raw['seed']!r}")
    tasks = raw["task_names"]
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) and t for t in tasks):
        raise ReportError(f"{path}: 'task_names' must be a non-empty list of strings")
    if len(set(tasks)) != len(tasks):
        raise ReportError(f"{path}: 'task_names' has duplicates: {tasks}")
    return RunMeta(
        run_name=raw["run_name"],
        method=raw["method"],
        benchmark=raw["benchmark"],
        protocol=raw["protocol"],
        seed=raw["seed"],
        task_names=tuple(tasks),
        commit=str(raw.get("commit", "unknown")),
        command=str(raw.get("command", "unknown")),
        machine=str(raw.get("machine", "unknown")),
    )


def read_csv_scalars(scalars_dir: str | Path) -> dict[str, Series]:
    """Reads the scalars written by TorchRL's ``CSVLogger``.

    ``CSVLogger(exp_name=name, log_dir=d)`` writes ``d/name/scalars/<metric>.csv`` with one
    ``step,value`` line per ``log_scalar`` call and no header; a ``/`` in ``<metric>`` is a
    sub-folder.

    Args:
        scalars_dir: the ``.../scalars`` folder.

    Returns:
        Metric name (``/``-separated, without ``.csv``) -> series.

    Raises:
        ReportError: a line is not ``step,value``.
    """
    scalars_dir = Path(scalars_dir)
    out: dict[str, Series] = {}
    for path in sorted(scalars_dir.rglob("*.csv")):
        name = path.relative_to(scalars_dir).with_suffix("").as_posix()
        pairs = []
        for lineno, line in enumerate(path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            parts = line.split(",")
            try:
                if len(parts) != 2:
                    raise ValueError
                # The step is written with str(), so a float step comes back as "30000.0".
                step_f, value = float(parts[0]), float(parts[1])
                if not step_f.is_integer():
                    raise ValueError
            except ValueError:
                raise ReportError(
                    f"{path}:{lineno}: expected 'step,value' with an integer step, got {line!r}"
                ) from None
            pairs.append((int(step_f), value))
        out[name] = Series.from_pairs(pairs)
    return out


def load_run(run_dir: str | Path) -> Run:
    """Loads one run directory: its metadata, its success series and the optional metrics.

    Raises:
        ReportError: no CSV logs, no :data:`SUCCESS_METRIC`, a per-task success for a task not
            in ``task_names``, or per-task success for only some of the tasks.
    """
    run_dir = Path(run_dir)
    meta = read_run_meta(run_dir)
    config = run_dir / CONFIG_FILE
    if config.is_file():
        # The settings the run used decide its protocol, whatever its metadata says.
        meta = dataclasses.replace(meta, protocol=protocol_from_config(config))
    scalars_dir = run_dir / "csv" / meta.run_name / "scalars"
    if not scalars_dir.is_dir():
        csv_dirs = sorted(p.name for p in (run_dir / "csv").glob("*") if p.is_dir())
        found = f" (csv/ holds {csv_dirs}, but run_name is {meta.run_name!r})" if csv_dirs else ""
        raise ReportError(f"{run_dir}: no CSV logs found; expected them in {scalars_dir}{found}")
    scalars = read_csv_scalars(scalars_dir)
    success = scalars.get(SUCCESS_METRIC)
    if success is None or not success.steps.size:
        raise ReportError(
            f"{run_dir}: metric {SUCCESS_METRIC!r} is missing or empty; found: {sorted(scalars)}"
        )
    logged_tasks = {
        name[len(PER_TASK_SUCCESS_PREFIX) :]: series
        for name, series in scalars.items()
        if name.startswith(PER_TASK_SUCCESS_PREFIX)
    }
    unknown = sorted(set(logged_tasks) - set(meta.task_names))
    if unknown:
        raise ReportError(
            f"{run_dir}: per-task success for tasks not in run_meta task_names: {unknown}"
        )
    absent = [t for t in meta.task_names if t not in logged_tasks]
    if logged_tasks and absent:
        raise ReportError(
            f"{run_dir}: per-task success is missing for tasks {absent} "
            f"(expected {PER_TASK_SUCCESS_PREFIX}<task> for every task in task_names)"
        )
    task_success = {t: logged_tasks[t] for t in meta.task_names} if logged_tasks else {}
    optional = {
        name: scalars[name]
        for name in OPTIONAL_METRICS
        if name in scalars and scalars[name].steps.size
    }
    return Run(
        path=run_dir,
        meta=meta,
        config=config if config.is_file() else None,
        success=success,
        task_success=task_success,
        scalars=optional,
    )


def protocol_from_config(path: str | Path) -> str:
    """The protocol of the run whose resolved ``config.yaml`` is at ``path``.

    Raises:
        ReportError: the file is not a YAML mapping with the env settings a protocol needs.
    """
    path = Path(path)
    try:
        cfg = OmegaConf.to_container(OmegaConf.load(path))
        return protocol_of(cfg["env"], cfg.get("eval_episodes"))
    except Exception as err:  # not YAML, not a mapping, or settings missing
        raise ReportError(f"{path}: cannot read the run's env settings ({err})") from None


def load_runs(roots: Sequence[str | Path]) -> list[Run]:
    """Finds and loads every run under ``roots`` (see :func:`find_run_dirs`, :func:`load_run`)."""
    return [load_run(d) for d in find_run_dirs(roots)]


def group_runs(runs: Sequence[Run]) -> dict[GroupKey, list[Run]]:
    """Groups runs by (benchmark, protocol, method); the seeds are the replicates.

    Returns:
        Groups sorted by benchmark, protocol (paper first) and method, each with its runs
        sorted by seed.

    Raises:
        ReportError: two runs of a group share a seed, or runs of one (benchmark, protocol) do
            not have the same task list (a method evaluated on a task subset would not be
            comparable).
    """
    if not runs:
        raise ReportError("no runs to group")
    groups: dict[GroupKey, list[Run]] = {}
    for run in runs:
        m = run.meta
        groups.setdefault(GroupKey(m.benchmark, m.protocol, m.method), []).append(run)
    tasks_of_panel: dict[tuple[str, str], Run] = {}
    for key, members in groups.items():
        members.sort(key=lambda r: r.meta.seed)
        seeds = [r.meta.seed for r in members]
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        if dup:
            paths = [str(r.path) for r in members if r.meta.seed in dup]
            raise ReportError(
                f"{key}: seed(s) {dup} appear more than once: {paths}; a report treats the runs "
                "of one method as seeds, so report runs of different settings separately"
            )
        for run in members:
            ref = tasks_of_panel.setdefault((key.benchmark, key.protocol), run)
            if set(run.meta.task_names) != set(ref.meta.task_names):
                raise ReportError(
                    f"inconsistent task lists for {key.benchmark}, protocol {key.protocol!r}: "
                    f"{ref.path} has {list(ref.meta.task_names)}, "
                    f"{run.path} has {list(run.meta.task_names)}"
                )
    return dict(sorted(groups.items(), key=lambda kv: _group_order(kv[0])))


def _group_order(key: GroupKey) -> tuple[str, int, str, str]:
    # Benchmarks alphabetically, the named protocols in order (paper first), custom ones after
    # them alphabetically, then methods.
    named = list(NAMED_PROTOCOLS)
    rank = named.index(key.protocol) if key.protocol in named else len(named)
    return key.benchmark, rank, key.protocol, key.method
