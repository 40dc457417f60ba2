"""What the reward pays along a path: the gripper driven through waypoints in a run's eval env.

For a run directory of recipes/train.py: rebuilds its eval env from ``config.yaml``, resets it
(each task on its first evaluation goal, as ``rollout_trace.py`` does) and, for one task, moves
the gripper through the given hand positions with a proportional controller (the one
Meta-World's scripted policies use: action = clip(25 * (target - hand))), holding each for
``--hold`` steps. After each waypoint it prints the hand and the tool centre (the point between
the two finger pads that the reward measures from), the tool centre's distance to the object,
the reward and Meta-World's reward terms (``grasp_reward``, ``in_place_reward``, ...). It shows
where a reward term switches on, e.g. from where a policy stops (``rollout_trace.py``):

    python benchmarks/reward_probe.py runs/single_task/small/button-press-topdown-v3_s1 \
        --to=-0.021,0.878,0.420 --to=-0.021,0.878,0.381 --to=-0.021,0.878,0.376

The env is stepped directly (Meta-World's own env under the TorchRL wrapper), so nothing here
is a training or evaluation number.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from run_loading import load_run

GAIN = 25.0  # Meta-World's scripted policies move the hand with this proportional gain
INFO_KEYS = ("success", "near_object", "grasp_reward", "in_place_reward", "obj_to_target")


def parse_point(text: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"a waypoint is x,y,z in metres, got {text!r}")
    return np.asarray(values)


def probe(
    run_dir: Path,
    waypoints: list[np.ndarray],
    *,
    task: str | None = None,
    hold: int = 30,
    gripper: float = 1.0,
) -> list[dict[str, float | list[float]]]:
    """One row per waypoint: hand, tool centre, tool-object distance, reward, reward terms."""
    if hold < 1:
        raise ValueError(f"hold must be >= 1 step, got {hold}")
    if not -1.0 <= gripper <= 1.0:
        raise ValueError(f"gripper must be in [-1, 1] (1: closed), got {gripper}")
    run = load_run(run_dir, agent=False)
    env, names = run.env, run.names
    try:
        task = names[0] if task is None else task
        if task not in names:
            raise ValueError(f"task {task!r} is not in the run's tasks {names}")
        env.reset()
        # The TorchRL env forwards unknown attributes to the gymnasium vector env it wraps.
        raw = env.base_env.envs[names.index(task)].unwrapped
        steps = hold * len(waypoints)
        if raw.curr_path_length + steps > raw.max_path_length:
            raise ValueError(
                f"{len(waypoints)} waypoints x {hold} steps exceed the env's episode of "
                f"{raw.max_path_length} steps: give fewer waypoints or a smaller --hold"
            )
        rows = []
        for target in waypoints:
            for _ in range(hold):
                hand = raw.get_endeff_pos()
                action = np.append(np.clip(GAIN * (target - hand), -1.0, 1.0), gripper)
                obs, reward, _, _, info = raw.step(action)
            tcp = raw.tcp_center
            rows.append(
                {
                    "hand": obs[0:3].tolist(),
                    "tcp": tcp.tolist(),
                    "tcp_to_object": float(np.linalg.norm(obs[4:7] - tcp)),
                    "reward": float(reward),
                    **{key: float(info[key]) for key in INFO_KEYS if key in info},
                }
            )
    finally:
        env.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument(
        "--to",
        dest="waypoints",
        type=parse_point,
        action="append",
        required=True,
        help="hand position x,y,z in metres (--to=x,y,z when x < 0); repeat for a path",
    )
    parser.add_argument("--task", default=None, help="one of the run's tasks (default: the first)")
    parser.add_argument("--hold", type=int, default=30, help="steps spent on each waypoint")
    parser.add_argument("--gripper", type=float, default=1.0, help="gripper action (1: closed)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = probe(args.run_dir, args.waypoints, task=args.task, hold=args.hold, gripper=args.gripper)

    def fmt(values: list[float]) -> str:
        return "[" + ", ".join(f"{v:+.3f}" for v in values) + "]"

    print(f"{'hand xyz':24s} {'tool centre xyz':24s} {'dist':>6s} {'reward':>6s}  terms")
    for row in rows:
        terms = "  ".join(f"{key} {row[key]:.3f}" for key in INFO_KEYS if key in row)
        print(
            f"{fmt(row['hand']):24s} {fmt(row['tcp']):24s} {row['tcp_to_object']:6.4f} "
            f"{row['reward']:6.2f}  {terms}"
        )


if __name__ == "__main__":
    main()
