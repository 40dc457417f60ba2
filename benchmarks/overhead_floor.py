"""The per-step cost of the calls themselves: the module step with every width cut to a few units.

The module benchmark (``module_throughput.py``) times forward + backward of a preset's actor and
twin critics (the critics vmapped as SACLoss runs them, task-grouped ids). This script runs the
same step on the preset's architecture with every hidden, projection and encoder width set to
``--width`` (PTSL's task-specific dimension to half of it) and one row per task, so that the
arithmetic is negligible. What is left is what a step pays whatever its size: Python, the torch
bindings and dispatcher, autograd's bookkeeping, the critics' parameter swap and vmap wrapping,
and the fixed cost of each kernel launch. The full-size step pays it too, on the main thread,
while the other threads of a multi-threaded step wait.

For each preset it prints the CPU time per step (fastest round and median), its ratio to MT-SAC
at the same budget (paired per round), and two counts for one step: the aten operations that
reach the dispatcher from Python or the autograd engine (a ``TorchDispatchMode`` sees them), and
the Python function calls (``sys.setprofile``).

    python benchmarks/overhead_floor.py
    python benchmarks/overhead_floor.py --families care_ptsl ptsl care --benchmarks MT10 MT50
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import torch
from module_throughput import BASELINE, FAMILIES, make_step  # a sibling script
from torch.utils._python_dispatch import TorchDispatchMode

from ptsl_torchrl.models import ARCHS
from ptsl_torchrl.params import PRESETS

#: Builder arguments that set a width; PTSL's ``ptsl_dim`` gets half of ``--width``.
WIDTH_KEYS = ("hidden_dim", "encoder_hidden_dim", "feature_dim", "task_encoding_dim")


def tiny_widths(name: str, width: int) -> dict[str, int]:
    """The builder arguments that cut every width of preset ``name`` to ``width``."""
    accepted = inspect.signature(ARCHS[PRESETS[name].arch]).parameters
    overrides = {key: width for key in WIDTH_KEYS if key in accepted}
    if "ptsl_dim" in accepted:
        overrides["ptsl_dim"] = max(1, width // 2)
    return overrides


class _CountOps(TorchDispatchMode):
    """Counts the aten operations dispatched while it is active."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None) -> Any:
        self.count += 1
        return func(*args, **(kwargs or {}))


def count_calls(step: Callable[[], None]) -> tuple[int, int]:
    """Aten operations and Python function calls of one run of ``step``."""
    with _CountOps() as ops:
        step()
    calls = 0

    def profiler(frame: Any, event: str, arg: Any) -> None:
        nonlocal calls
        if event == "call":
            calls += 1

    sys.setprofile(profiler)
    try:
        step()
    finally:
        sys.setprofile(None)
    return ops.count, calls


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=8, help="every hidden and encoder width")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--rounds", type=int, default=10, help="timed rounds")
    parser.add_argument("--iters", type=int, default=50, help="steps per round and preset")
    parser.add_argument("--benchmarks", nargs="+", choices=["MT10", "MT50"], default=["MT10"])
    parser.add_argument(
        "--families",
        nargs="+",
        choices=FAMILIES,
        default=["care_ptsl"],
        help=f"preset families to time ({BASELINE} is always timed)",
    )
    parser.add_argument(
        "--clock", choices=["wall", "cpu"], default="cpu", help="wall clock or process CPU time"
    )
    args = parser.parse_args(argv)
    if min(args.width, args.threads, args.rounds, args.iters) < 1:
        parser.error("--width, --threads, --rounds and --iters must be positive")
    torch.set_num_threads(args.threads)
    families = [f for f in FAMILIES if f in {*args.families, BASELINE}]
    steps: dict[tuple[str, str], Callable[[], None]] = {}
    for bench in args.benchmarks:
        for family in families:
            name = f"{family}_{bench.lower()}"
            batch = PRESETS[name].num_tasks  # one row per task
            steps[(bench, family)] = make_step(
                name, batch, "grouped", overrides=tiny_widths(name, args.width)
            )
    counts = {key: count_calls(step) for key, step in steps.items()}  # also the warm-up
    for step in steps.values():
        for _ in range(3):
            step()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    times: dict[tuple[str, str], list[float]] = {key: [] for key in steps}
    order = list(steps.items())
    for round_ in range(args.rounds):
        for key, step in order if round_ % 2 == 0 else order[::-1]:
            start = clock()
            for _ in range(args.iters):
                step()
            times[key].append((clock() - start) / args.iters * 1e3)

    print(
        f"widths {args.width} (ptsl_dim {max(1, args.width // 2)}), one row per task, "
        f"{args.threads} threads, {args.clock} clock, {args.rounds} rounds x {args.iters} "
        "steps; forward + backward of actor + twin critics (vmap), grouped task ids"
    )
    print(
        f"{'benchmark':9s} {'preset':14s} {'ms/step':>8s} {'median':>8s} {'/ budget':>9s} "
        f"{'aten ops':>9s} {'py calls':>9s}"
    )
    for (bench, family), values in times.items():
        base = times[(bench, BASELINE)]
        ratio = statistics.median(a / b for a, b in zip(values, base, strict=True))
        ops, calls = counts[(bench, family)]
        print(
            f"{bench:9s} {family:14s} {min(values):8.3f} {statistics.median(values):8.3f} "
            f"{ratio:9.2f} {ops:9d} {calls:9d}"
        )


if __name__ == "__main__":
    main()
