"""Turn logged training runs into figures and markdown/JSON result tables.

Finds every run directory (a folder with ``run_meta.json``) at any depth under the given roots, so
a sweep folder with nested run directories gives one report; reads each run's CSV logs; groups the
runs by (benchmark, protocol, method) with seeds as replicates; and writes into ``--out``
``success_curve.png``, rliable's figures per (benchmark, protocol) (``aggregate_*.png``,
``improvement_*.png``, ``profile_*.png``), ``alpha_entropy.png`` when runs logged SAC's
``train/alpha`` or ``train/entropy``, ``report.md`` and ``report.json``
(see :mod:`ptsl_torchrl.analysis`). For every run and seed the report gives the first eval step
whose success reaches ``--threshold`` (default 0.9), the final success and the wall time. The
bootstrap is seeded: the same runs give the same report.

Usage::

    python recipes/report.py runs/ --out docs/results/my_report --steps 0,100000,final
    python recipes/report.py runs/a runs/b --out report --steps 0,30000,final
    python recipes/report.py runs/sanity --out report --threshold 0.8

Exit status: 0 on success, 2 on bad input (no runs, missing metrics, inconsistent task lists).
"""

from __future__ import annotations

import argparse
import math
import shlex
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no window

from ptsl_torchrl.analysis import (
    DEFAULT_RESAMPLES,
    DEFAULT_THRESHOLD,
    ReportError,
    default_machine,
    write_report,
)

_REPO = Path(__file__).resolve().parent.parent


def _parse_steps(text: str) -> list[int | None]:
    steps: list[int | None] = []
    for token in text.split(","):
        token = token.strip().replace("_", "")
        if token == "final":
            steps.append(None)
        elif token.isdigit():
            steps.append(int(token))
        else:
            raise argparse.ArgumentTypeError(
                f"bad step {token!r}: allowed are non-negative integers and 'final', "
                "comma-separated (e.g. 0,30000,final)"
            )
    return steps


def _parse_threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"bad threshold {text!r}: a success rate in [0, 1]")
    return value


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"],
            cwd=_REPO,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="recipes/report.py",
        description="Success curves and result tables from logged runs.",
    )
    p.add_argument("roots", nargs="+", type=Path, help="folders searched for run directories")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument(
        "--steps",
        type=_parse_steps,
        default=[None],
        help="env steps per task to tabulate, comma-separated; 'final' is each group's last "
        "common step (default: final)",
    )
    p.add_argument(
        "--bootstrap-resamples",
        type=int,
        default=DEFAULT_RESAMPLES,
        help=f"bootstrap resamples of every confidence interval (default: {DEFAULT_RESAMPLES})",
    )
    p.add_argument("--bootstrap-seed", type=int, default=0, help="bootstrap seed (default: 0)")
    p.add_argument(
        "--threshold",
        type=_parse_threshold,
        default=DEFAULT_THRESHOLD,
        help="success rate whose first reaching step is reported per run and seed "
        f"(default: {DEFAULT_THRESHOLD})",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    command = shlex.join(["python", "recipes/report.py", *argv])
    try:
        paths = write_report(
            args.roots,
            args.out,
            steps=args.steps,
            command=command,
            report_commit=_git_commit(),
            machine=default_machine(),
            num_resamples=args.bootstrap_resamples,
            bootstrap_seed=args.bootstrap_seed,
            threshold=args.threshold,
        )
    except ReportError as err:
        print(f"report.py: error: {err}", file=sys.stderr)
        return 2
    for path in paths.values():
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
