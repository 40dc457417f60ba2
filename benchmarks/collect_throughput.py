"""Transitions/s of our TorchRL collector vs raw gymnasium stepping of Meta-World's vector env.

Both sides use uniform random actions and the same episode length. The raw side is
``gym.make_vec("Meta-World/<benchmark>")`` stepped with numpy actions (its own autoreset); ours is
``make_metaworld_env`` + TorchRL's ``Collector``.

Within a round the two sides take turns, one collector batch (50 vector steps) at a time, and each
side's time is summed over its turns. A machine whose speed drifts (other jobs starting, stopping,
sharing the core) then slows both sides alike, so the round's ratio compares them under the same
load. Timing each side in one block instead let the two land in different load phases: the same
code measured 0.78 and 0.91 in two runs a few minutes apart. The table gives the best round of
each side and the median of the per-round ratios; the per-round ratios are printed too (they
still scatter by about ±0.05 on a 2-core machine, see docs/results/benchmarks.md).

    python benchmarks/collect_throughput.py --benchmark MT10 --frames 10000 --rounds 3

``--clock cpu`` times with this process's CPU time (``time.process_time()``) instead of wall time,
so that time the process spends waiting for a core does not count against either side. It is valid
for sync stepping only: async stepping works in subprocesses whose CPU time this process does not
see, so async rows are reported as n/a under ``--clock cpu``.

The last line printed is the headline: ``collector/raw ratio: <value>`` (sync stepping).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import gymnasium as gym
import metaworld  # noqa: F401  (registers the Meta-World gymnasium ids)
import numpy as np
import torch

from ptsl_torchrl.data import make_collector
from ptsl_torchrl.envs import make_metaworld_env

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
#: Vector steps per collector batch, and so per turn of each side.
STEPS_PER_TURN = 50


def paired_round(
    raw_env: gym.vector.VectorEnv,
    strategy: str,
    args: argparse.Namespace,
    clock: Callable[[], float],
) -> tuple[float, float]:
    """Transitions/s of (raw, collector) over one round of alternating turns."""
    # A fresh env per round (built outside the timing): the collector closes its env when it is
    # exhausted. Goals are drawn once per process, so this costs ~1 s (sync).
    env = make_metaworld_env(
        args.benchmark,
        vector_strategy=strategy,
        max_episode_steps=args.max_episode_steps,
        seed=1,
    )
    frames_per_turn = env.batch_size.numel() * STEPS_PER_TURN
    turns = args.frames // frames_per_turn
    collector = make_collector(
        env,
        None,
        frames_per_batch=frames_per_turn,
        total_frames=turns * frames_per_turn,
        init_random_frames=turns * frames_per_turn,
    )
    batches = iter(collector)
    raw_env.reset(seed=0)
    raw_time = ours_time = 0.0
    raw_frames = ours_frames = 0
    for _ in range(turns):
        start = clock()
        for _ in range(STEPS_PER_TURN):
            raw_env.step(raw_env.action_space.sample())
        raw_time += clock() - start
        raw_frames += STEPS_PER_TURN * raw_env.num_envs

        start = clock()
        batch = next(batches)
        ours_time += clock() - start
        ours_frames += batch.numel()
    collector.shutdown()
    return raw_frames / raw_time, ours_frames / ours_time


def measure(strategy: str, args: argparse.Namespace) -> tuple[float, float, list[float]]:
    """Best raw rate, best collector rate, and the per-round collector/raw ratios."""
    clock = CLOCKS[args.clock]
    raw_env = gym.make_vec(
        f"Meta-World/{args.benchmark}",
        vector_strategy=strategy,
        seed=1,
        max_episode_steps=args.max_episode_steps,
    )
    rounds = [paired_round(raw_env, strategy, args, clock) for _ in range(args.rounds)]
    raw_env.close()
    ratios = [ours / raw for raw, ours in rounds]
    return max(r for r, _ in rounds), max(o for _, o in rounds), ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--benchmark", default="MT10", choices=["MT10", "MT50"])
    parser.add_argument("--frames", type=int, default=10_000, help="transitions per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--max-episode-steps", type=int, default=500)
    parser.add_argument("--strategies", default="sync,async")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--clock",
        default="wall",
        choices=sorted(CLOCKS),
        help="wall: elapsed time; cpu: this process's CPU time (sync stepping only)",
    )
    args = parser.parse_args()
    strategies = args.strategies.split(",")
    unknown = [s for s in strategies if s not in ("sync", "async")]
    if unknown:
        parser.error(f"unknown strategies {unknown}: expected sync and/or async")
    num_tasks = 10 if args.benchmark == "MT10" else 50
    if args.frames < num_tasks * STEPS_PER_TURN:
        parser.error(f"--frames must be at least {num_tasks * STEPS_PER_TURN} for {args.benchmark}")
    torch.set_num_threads(args.threads)
    np.random.seed(0)

    results: dict[str, tuple[float, float, list[float]] | None] = {}
    for strategy in strategies:
        # Async work happens in worker processes, invisible to this process's CPU clock.
        cpu_blind = args.clock == "cpu" and strategy == "async"
        results[strategy] = None if cpu_blind else measure(strategy, args)
    print(
        f"{args.benchmark}, {args.frames} random-action transitions per side and round, "
        f"{args.rounds} rounds, {args.clock} clock"
    )
    print(f"{'stepping':10s} {'raw gymnasium /s':>18s} {'collector /s':>14s} {'ratio':>7s}  rounds")
    for strategy, result in results.items():
        if result is None:
            print(f"{strategy:10s} {'n/a':>18s} {'n/a':>14s} {'n/a':>7s}")
            continue
        raw, ours, ratios = result
        per_round = " ".join(f"{r:.3f}" for r in ratios)
        ratio = statistics.median(ratios)
        print(f"{strategy:10s} {raw:18,.0f} {ours:14,.0f} {ratio:7.3f}  {per_round}")
    head = results.get("sync") or next((r for r in results.values() if r is not None), None)
    if head is None:
        print("collector/raw ratio: n/a")
    else:
        print(f"collector/raw ratio: {statistics.median(head[2]):.3f}")


if __name__ == "__main__":
    main()
