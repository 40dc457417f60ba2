"""Time the training loop end to end: env steps per task per second, updates included.

Every run is ``recipes/train.py``'s ``train(cfg)`` itself, on a config composed from an
experiment preset (``+experiment=<method>_<benchmark>_<protocol>``: its network shapes, its
env and its batch size), with no evaluation and no checkpoint. A run takes
``--random-steps`` env steps of random actions (filling the buffer), ``--warmup-steps`` steps
of training (the first updates, the compile or the CUDA graph recording among them), then
``--steps`` measured steps. The rate is read from the run's own log: ``time/sps`` (steps since
the loop started / seconds since then) at the first and the last measured step gives the rate
between them, so env and network construction, the random phase, the warm-up and the compile
are left out; they are reported apart (``setup_s``: everything outside the loop; ``warm_s``:
the random phase and the warm-up; ``compile_s``: the run's logged ``time/compile_s``).

Arms: collection ``serial`` or ``async`` (``collector=async collector.num_workers=N``; skipped
with a note where ``configs/collector/async.yaml`` does not exist), and the update ``eager``,
``compiled`` (``algo.compile=true``) or ``cudagraphs`` (``algo.compile=true
algo.cudagraphs=true``, CUDA only). Each round runs every arm once, in an order that rotates
from round to round, so that a shared, noisy machine slows all arms alike; the ratios
(``async/serial``, ``<update>/eager``: of steps per second, > 1 is faster) are taken per round
and their median is reported with the medians of the rates, as a markdown table and (``--out``)
a JSON file. The last lines project the wall time of 1M env steps per task on MT10 and 2M on
MT50 from the measured rates.

Examples::

    python benchmarks/train_throughput.py --quick
    python benchmarks/train_throughput.py --updates eager compiled --rounds 2
    python benchmarks/train_throughput.py --device cuda --benchmarks MT10 MT50 \\
        --collectors serial async --workers 8 --updates eager cudagraphs --out runs/tt.json
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
BENCHMARKS = ("MT10", "MT50")
METHODS = ("care_ptsl", "mtsac")
COLLECTORS = ("serial", "async")
UPDATES = ("eager", "compiled", "cudagraphs")
#: Env steps per task of a full run, for the projected wall time.
FULL_RUN_STEPS = {"MT10": 1_000_000, "MT50": 2_000_000}
#: ``--tiny``: two tasks, small networks, 10-step episodes (a smoke test, not a measurement).
TINY = {
    "env.benchmark": "[reach-v3,drawer-close-v3]",
    "env.max_episode_steps": "10",
    "model.hidden_dim": "16",
    "algo.batch_size": "20",
    "threads": "1",
}
TINY_MODEL = {"care_ptsl": {"model.ptsl_dim": "4"}}
UPDATE_OVERRIDES = {
    "eager": {"algo.compile": "false", "algo.cudagraphs": "false"},
    "compiled": {"algo.compile": "true", "algo.cudagraphs": "false"},
    "cudagraphs": {"algo.compile": "true", "algo.cudagraphs": "true"},
}


def load_train() -> ModuleType:
    """``recipes/train.py`` as a module (its ``train(cfg)`` is what is timed)."""
    spec = importlib.util.spec_from_file_location("recipe_train", ROOT / "recipes" / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def async_available() -> bool:
    """Whether this checkout has the async collector's config group."""
    return (CONFIGS / "collector" / "async.yaml").is_file()


def run_overrides(
    args: argparse.Namespace,
    benchmark: str,
    method: str,
    collector: str,
    update: str,
    run_dir: Path,
) -> list[str]:
    """The Hydra overrides of one run: preset, schedule, arm, then ``--override``."""
    random_steps, warm, steps = args.random_steps, args.warmup_steps, args.steps
    values: dict[str, str] = {
        "+experiment": f"{method}_{benchmark.lower()}_{args.protocol}",
        "device": args.device,
        "seed": str(args.seed),
        "total_steps": str(random_steps + warm + steps),
        "algo.init_random_steps": str(random_steps),
        "algo.utd_ratio": str(args.utd_ratio),
        "algo.compile_warmup": str(args.compile_warmup),
        "eval_every": "0",
        "checkpoint_every": "0",
        "logger": "csv",
        "logger.log_every": str(math.gcd(random_steps + warm, steps)),
        "progress": "false",
        "run_dir": str(run_dir),
        **UPDATE_OVERRIDES[update],
    }
    if args.tiny:
        values |= TINY | TINY_MODEL.get(method, {})
    if args.batch_size is not None:
        values["algo.batch_size"] = str(args.batch_size)
    if args.threads is not None:
        values["threads"] = str(args.threads)
    if (CONFIGS / "collector" / f"{collector}.yaml").is_file():
        values["collector"] = collector
    if collector == "async":
        workers = args.workers_mt50 if benchmark == "MT50" else args.workers
        values["collector.num_workers"] = str(workers)
    for item in args.override:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--override takes key=value items, got {item!r}")
        values[key] = value
    return [f"{key}={value}" for key, value in values.items()]


def _read_sps(run_dir: Path) -> dict[int, float]:
    files = list(run_dir.glob("csv/*/scalars/time/sps.csv"))
    if len(files) != 1:
        raise RuntimeError(f"expected one time/sps log under {run_dir}, found {len(files)}")
    with files[0].open() as f:
        return {int(float(step)): float(value) for step, value in csv.reader(f)}


class StoppedError(RuntimeError):
    """A run ended early on a stop signal (SIGTERM, SIGINT): no further run is started."""


def time_run(train: ModuleType, overrides: list[str], start_step: int, end_step: int) -> dict:
    """One training run; its rate between ``start_step`` and ``end_step`` and its one-time
    costs (seconds)."""
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    torch.compiler.reset()  # every run compiles its own update, from a clean cache
    began = time.perf_counter()
    out = train.train(cfg)
    total = time.perf_counter() - began
    if out["stopped_by"]:
        raise StoppedError(f"the run was stopped by {out['stopped_by']}")
    sps = _read_sps(Path(cfg.run_dir))
    if start_step not in sps or end_step not in sps:
        raise RuntimeError(f"time/sps was not logged at steps {start_step} and {end_step}")
    # time/sps at step s is s / (seconds since the loop started)
    t_start, t_end = start_step / sps[start_step], end_step / sps[end_step]
    return {
        "sps": (end_step - start_step) / (t_end - t_start),
        "measured_s": t_end - t_start,
        "warm_s": t_start,
        "setup_s": total - t_end,
        "compile_s": out.get("time/compile_s"),
        "updates": out["updates"],
        "total_s": total,
    }


def arms(args: argparse.Namespace) -> list[tuple[str, str, str, str]]:
    """Every (benchmark, method, collector, update) to run in each round."""
    return [
        (benchmark, method, collector, update)
        for benchmark in args.benchmarks
        for method in args.methods
        for collector in args.collectors
        for update in args.updates
    ]


def _median(values: Sequence[float]) -> float | None:
    return statistics.median(values) if values else None


def summarize(
    runs: list[dict], all_arms: list[tuple[str, str, str, str]], *, tiny: bool = False
) -> tuple[list, list]:
    """Per-arm medians (and projections), and per-round ratios with their medians."""
    by_key = {(r["round"], *r["arm"]): r for r in runs if r.get("sps")}
    rounds = sorted({r["round"] for r in runs})
    summary = []
    for arm in all_arms:
        done = [by_key[(k, *arm)] for k in rounds if (k, *arm) in by_key]
        sps = _median([r["sps"] for r in done])
        compile_s = _median([r["compile_s"] for r in done if r["compile_s"] is not None])
        row = {
            "benchmark": arm[0],
            "method": arm[1],
            "collector": arm[2],
            "update": arm[3],
            "rounds": len(done),
            "sps": sps,
            "sps_per_round": [r["sps"] for r in done],
            "setup_s": _median([r["setup_s"] for r in done]),
            "warm_s": _median([r["warm_s"] for r in done]),
            "compile_s": compile_s,
            "failed": sum(1 for r in runs if tuple(r["arm"]) == arm and r.get("error")),
        }
        if sps and not tiny:
            full = FULL_RUN_STEPS.get(arm[0])
            row["projected_full_run_h"] = (
                None if full is None else (full / sps + (compile_s or 0.0)) / 3600
            )
        summary.append(row)
    ratios = []
    pairs = [(arm, (arm[0], arm[1], "serial", arm[3]), "async/serial") for arm in all_arms]
    pairs = [p for p in pairs if p[0][2] == "async"]
    pairs += [
        (arm, (arm[0], arm[1], arm[2], "eager"), f"{arm[3]}/eager")
        for arm in all_arms
        if arm[3] != "eager"
    ]
    for arm, base, label in pairs:
        if base not in all_arms:
            continue
        per_round = [
            by_key[(k, *arm)]["sps"] / by_key[(k, *base)]["sps"]
            for k in rounds
            if (k, *arm) in by_key and (k, *base) in by_key
        ]
        ratios.append(
            {
                "benchmark": arm[0],
                "method": arm[1],
                "arm": f"{arm[2]}/{arm[3]}",
                "ratio": label,
                "per_round": per_round,
                "median": _median(per_round),
            }
        )
    return summary, ratios


def _fmt(value: float | None, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def markdown(summary: list[dict], ratios: list[dict], args: argparse.Namespace) -> str:
    """The results as markdown tables."""
    lines = [
        f"Env steps per task per second, updates included (utd {args.utd_ratio}, "
        f"{args.steps} measured steps after {args.random_steps} random and "
        f"{args.warmup_steps} warm-up steps; device {args.device}; median of the rounds).",
        "",
        "| benchmark | method | collector | update | rounds | steps/s | setup s | warm s "
        "| compile s | projected full run h |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in summary:
        lines.append(
            f"| {row['benchmark']} | {row['method']} | {row['collector']} | {row['update']} "
            f"| {row['rounds']} | {_fmt(row['sps'])} | {_fmt(row['setup_s'])} "
            f"| {_fmt(row['warm_s'])} | {_fmt(row['compile_s'])} "
            f"| {_fmt(row.get('projected_full_run_h'), 2)} |"
        )
    if ratios:
        lines += [
            "",
            "| benchmark | method | arm | ratio (of steps/s) | per round | median |",
            "|---|---|---|---|---|---:|",
        ]
        for r in ratios:
            rounds = ", ".join(f"{v:.3f}" for v in r["per_round"]) or "n/a"
            lines.append(
                f"| {r['benchmark']} | {r['method']} | {r['arm']} | {r['ratio']} | {rounds} "
                f"| {_fmt(r['median'], 3)} |"
            )
    return "\n".join(lines)


def projections(summary: list[dict]) -> list[str]:
    """One line per arm: the wall time of a full run at the measured rate."""
    lines = []
    for row in summary:
        if row.get("projected_full_run_h") is not None:
            steps = FULL_RUN_STEPS[row["benchmark"]]
            lines.append(
                f"projected {steps:,} env steps per task on {row['benchmark']}, {row['method']}, "
                f"{row['collector']}/{row['update']}: {row['projected_full_run_h']:.1f} h"
            )
    return lines


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    cuda = torch.cuda.is_available()
    parser.add_argument("--benchmarks", nargs="+", choices=BENCHMARKS, default=["MT10"])
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--collectors", nargs="+", choices=COLLECTORS, default=list(COLLECTORS))
    parser.add_argument(
        "--updates",
        nargs="+",
        choices=UPDATES,
        default=None,
        help="default: eager and cudagraphs on CUDA, eager alone on a CPU (where compiling "
        "the full-size update takes minutes: add compiled to time it)",
    )
    parser.add_argument("--protocol", choices=("paper", "mwplus"), default="paper")
    parser.add_argument("--device", default="cuda" if cuda else "cpu")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=40, help="measured env steps per task")
    parser.add_argument("--warmup-steps", type=int, default=10)
    parser.add_argument("--random-steps", type=int, default=150)
    parser.add_argument(
        "--batch-size", type=int, default=None, help="default: the preset's (1280, MT50 1250)"
    )
    parser.add_argument("--utd-ratio", type=float, default=1.0)
    parser.add_argument("--compile-warmup", type=int, default=1, help="algo.compile_warmup")
    parser.add_argument("--workers", type=int, default=4, help="async workers on MT10")
    parser.add_argument("--workers-mt50", type=int, default=8, help="async workers on MT50")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--time-budget",
        type=float,
        default=None,
        help="seconds: start no new round that would end past it (the first always runs)",
    )
    parser.add_argument(
        "--override", nargs="*", default=[], help="extra key=value Hydra overrides of every run"
    )
    parser.add_argument("--out", type=Path, default=None, help="JSON results (and .md beside)")
    parser.add_argument(
        "--quick", action="store_true", help="smoke test: 1 round, 20 random + 5 + 10 steps"
    )
    parser.add_argument(
        "--tiny",
        action="store_true",
        help="2 tasks, hidden 16, 10-step episodes, batch 20, 1 thread (tests; no projections)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.random_steps, args.warmup_steps, args.steps = 1, 20, 5, 10
    if args.updates is None:
        args.updates = ["eager", "cudagraphs"] if args.device.startswith("cuda") else ["eager"]
    for name in ("rounds", "steps", "warmup_steps", "random_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    compiled_updates = (args.compile_warmup + 4) / args.utd_ratio
    if any(u != "eager" for u in args.updates) and args.warmup_steps < compiled_updates:
        parser.error(
            f"--warmup-steps must be >= {math.ceil(compiled_updates)}: the compile (and a CUDA "
            "graph's recording) must be over before the measured steps"
        )
    if "cudagraphs" in args.updates and not args.device.startswith("cuda"):
        parser.error("--updates cudagraphs needs --device cuda")
    return args


def write_results(
    args: argparse.Namespace, runs: list[dict], all_arms: list, wall_s: float
) -> tuple[str, list[str]]:
    """The tables and projections; with ``--out``, written as JSON and markdown (after every
    run, so that a run cut short by a time limit keeps what was measured)."""
    summary, ratios = summarize(runs, all_arms, tiny=args.tiny)
    table = markdown(summary, ratios, args)
    lines = projections(summary)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        result = {
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "machine": {
                "platform": platform.platform(),
                "torch": torch.__version__,
                "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
                "cpus": os.cpu_count(),
                "torch_threads": torch.get_num_threads(),
            },
            "runs": runs,
            "summary": summary,
            "ratios": ratios,
            "wall_s": wall_s,
        }
        args.out.write_text(json.dumps(result, indent=2))
        args.out.with_suffix(".md").write_text(table + "\n\n" + "\n".join(lines) + "\n")
    return table, lines


def main(argv: Sequence[str] | None = None) -> int:
    """Run the rounds, print the tables and the projections, write ``--out``."""
    args = parse_args(argv)
    if "async" in args.collectors and not async_available():
        print("note: configs/collector/async.yaml does not exist here: the async arm is skipped")
        args.collectors = [c for c in args.collectors if c != "async"] or ["serial"]
    all_arms = arms(args)
    train = load_train()
    start_step = args.random_steps + args.warmup_steps
    end_step = start_step + args.steps
    runs: list[dict[str, Any]] = []
    began = time.perf_counter()
    stopped = False
    with tempfile.TemporaryDirectory(prefix="train_throughput_") as scratch:
        for k in range(args.rounds):
            elapsed = time.perf_counter() - began
            if k and args.time_budget is not None and elapsed * (k + 1) / k > args.time_budget:
                print(f"time budget: stopping after {k} round(s) ({elapsed:.0f} s)")
                break
            shift = k % len(all_arms)
            for arm in all_arms[shift:] + all_arms[:shift]:
                run_dir = Path(scratch) / f"r{k}_{'_'.join(arm)}"
                record: dict[str, Any] = {"round": k, "arm": list(arm)}
                try:
                    overrides = run_overrides(args, *arm, run_dir)
                    record["overrides"] = overrides
                    record.update(time_run(train, overrides, start_step, end_step))
                    print(
                        f"round {k} {'/'.join(arm)}: {record['sps']:.1f} steps/s "
                        f"(setup {record['setup_s']:.1f} s, warm {record['warm_s']:.1f} s, "
                        f"compile {_fmt(record['compile_s'])} s)",
                        flush=True,
                    )
                except StoppedError as err:
                    record["error"], stopped = str(err), True
                except Exception as err:  # one arm failing leaves the others' results
                    record["error"] = f"{type(err).__name__}: {err}"
                    print(f"round {k} {'/'.join(arm)} failed: {record['error']}", flush=True)
                    traceback.print_exc()
                runs.append(record)
                write_results(args, runs, all_arms, time.perf_counter() - began)
                if stopped:
                    break
            if stopped:
                print("stopped by a signal: the results so far are kept")
                break
    table, lines = write_results(args, runs, all_arms, time.perf_counter() - began)
    print()
    print(table)
    print("\n".join(lines))
    if args.out is not None:
        print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    return 0 if all("error" not in r for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
