"""Transitions/s of our TorchRL collector vs raw gymnasium stepping of Meta-World's vector env.

Both sides use uniform random actions and the same episode length. The raw side is
``gym.make_vec("Meta-World/<benchmark>")`` stepped with numpy actions (its own autoreset); ours is
``make_metaworld_env`` + TorchRL's ``Collector``. Rounds alternate raw/ours so that machine noise
hits both alike; the best round of each is reported.

    python benchmarks/collect_throughput.py --benchmark MT10 --frames 10000 --rounds 3

``--clock cpu`` times with this process's CPU time (``time.process_time()``) instead of wall time,
so that other processes competing for the cores do not count against either side. It is valid for
sync stepping only: async stepping works in subprocesses whose CPU time this process does not see,
so async rows are reported as n/a under ``--clock cpu``.

The last line printed is the headline: ``collector/raw ratio: <value>`` (sync stepping).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import metaworld  # noqa: F401  (registers the Meta-World gymnasium ids)
import numpy as np
import torch
from torchrl.envs import EnvBase

from ptsl_torchrl.data import make_collector
from ptsl_torchrl.envs import make_metaworld_env

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def raw_rate(venv: gym.vector.VectorEnv, frames: int, clock: Callable[[], float]) -> float:
    venv.reset(seed=0)
    steps = frames // venv.num_envs
    start = clock()
    for _ in range(steps):
        venv.step(venv.action_space.sample())
    return steps * venv.num_envs / (clock() - start)


def collector_rate(env: EnvBase, frames: int, clock: Callable[[], float]) -> float:
    num_tasks = env.batch_size.numel()
    collector = make_collector(
        env,
        None,
        frames_per_batch=num_tasks * 50,
        total_frames=frames,
        init_random_frames=frames,
    )
    start = clock()
    collected = 0
    for batch in collector:
        collected += batch.numel()
    rate = collected / (clock() - start)
    collector.shutdown()
    return rate


def measure(strategy: str, args: argparse.Namespace) -> tuple[float, float]:
    clock = CLOCKS[args.clock]
    raw_env = gym.make_vec(
        f"Meta-World/{args.benchmark}",
        vector_strategy=strategy,
        seed=1,
        max_episode_steps=args.max_episode_steps,
    )
    raw_best, ours_best = 0.0, 0.0
    for _ in range(args.rounds):
        raw_best = max(raw_best, raw_rate(raw_env, args.frames, clock))
        # A fresh env per round (built outside the timing): the collector closes its env when
        # it is exhausted. Goals are drawn once per process, so this costs ~1 s (sync).
        ours = make_metaworld_env(
            args.benchmark,
            vector_strategy=strategy,
            max_episode_steps=args.max_episode_steps,
            seed=1,
        )
        ours_best = max(ours_best, collector_rate(ours, args.frames, clock))
    raw_env.close()
    return raw_best, ours_best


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
    torch.set_num_threads(args.threads)
    np.random.seed(0)

    results: dict[str, tuple[float, float] | None] = {}
    for strategy in strategies:
        # Async work happens in worker processes, invisible to this process's CPU clock.
        cpu_blind = args.clock == "cpu" and strategy == "async"
        results[strategy] = None if cpu_blind else measure(strategy, args)
    print(
        f"{args.benchmark}, {args.frames} random-action transitions per round, "
        f"best of {args.rounds}, {args.clock} clock"
    )
    print(f"{'stepping':10s} {'raw gymnasium /s':>18s} {'collector /s':>14s} {'ratio':>7s}")
    for strategy, result in results.items():
        if result is None:
            print(f"{strategy:10s} {'n/a':>18s} {'n/a':>14s} {'n/a':>7s}")
        else:
            raw, ours = result
            print(f"{strategy:10s} {raw:18,.0f} {ours:14,.0f} {ours / raw:7.3f}")
    head = results.get("sync") or next((r for r in results.values() if r is not None), None)
    if head is None:
        print("collector/raw ratio: n/a")
    else:
        raw, ours = head
        print(f"collector/raw ratio: {ours / raw:.3f}")


if __name__ == "__main__":
    main()
