"""Where a policy goes: one episode per task, traced step by step.

For a run directory of recipes/train.py: rebuilds the eval env and the networks from its
``config.yaml``, loads its checkpoint, rolls out one episode per task with the policy's mean
action (as the evaluation does) and prints, at a few steps, the gripper's position (observation
0-2), its opening (3), the first object's position (4-6), the gripper-object distance, the
action, the reward and whether the task counts as solved. ``--scripted`` runs Meta-World's
scripted expert policy for each task instead, through the same env: if it succeeds where the
learned policy does not, the task is solvable within the episode and the policy is what fails.

    python benchmarks/rollout_trace.py runs/single_task/<preset>/<run>
    python benchmarks/rollout_trace.py runs/single_task/<preset>/<run> --scripted --every 5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from metaworld.policies import ENV_POLICY_MAP
from run_loading import load_run
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ptsl_torchrl import keys


def scripted_policy(names: list[str]):
    """A TensorDict policy that acts with each task's Meta-World scripted expert."""
    missing = [name for name in names if name not in ENV_POLICY_MAP]
    if missing:
        raise SystemExit(f"no scripted policy in metaworld for {missing}")
    experts = [ENV_POLICY_MAP[name]() for name in names]

    def act(td: TensorDict) -> TensorDict:
        obs = td[keys.OBSERVATION].numpy()
        actions = [
            torch.as_tensor(e.get_action(o), dtype=torch.float32)
            for e, o in zip(experts, obs, strict=True)
        ]
        td[keys.ACTION] = torch.stack(actions).clamp(-1.0, 1.0)
        return td

    return act


@torch.no_grad()
def trace(run_dir: Path, scripted: bool) -> tuple[list[str], TensorDict, int]:
    run = load_run(run_dir, agent=not scripted)
    policy = scripted_policy(run.names) if scripted else run.actor
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = run.env.rollout(int(run.cfg.env.max_episode_steps), policy, break_when_any_done=False)
    run.env.close()
    return run.names, td, run.env_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--scripted", action="store_true", help="Meta-World's expert policy")
    parser.add_argument("--every", type=int, default=10, help="print every this many steps")
    args = parser.parse_args()
    torch.set_num_threads(1)
    names, td, env_steps = trace(args.run_dir, args.scripted)
    who = "scripted expert" if args.scripted else f"policy at env step {env_steps} (mean action)"
    print(f"{args.run_dir}: {who}")

    def fmt(values: torch.Tensor) -> str:
        return "[" + ", ".join(f"{v:+.3f}" for v in values.tolist()) + "]"

    for i, name in enumerate(names):
        obs, action = td[keys.OBSERVATION][i], td[keys.ACTION][i]
        reward = td[keys.NEXT, keys.REWARD][i].reshape(-1)
        success = td[keys.NEXT, keys.SUCCESS][i].reshape(-1)
        first = int(success.nonzero()[0]) if success.any() else None
        print(f"\n{name}: return {reward.sum():.0f}, first success at step {first}")
        print(
            f"{'t':>4s}  {'gripper xyz':24s} {'open':>5s}  {'object xyz':24s} {'dist':>6s}  "
            f"{'action':32s} {'reward':>6s}"
        )
        horizon = obs.shape[0]
        for t in sorted(set(range(0, horizon, args.every)) | {horizon - 1}):
            o = obs[t]
            dist = float((o[4:7] - o[0:3]).norm())
            print(
                f"{t:4d}  {fmt(o[0:3]):24s} {float(o[3]):5.2f}  {fmt(o[4:7]):24s} {dist:6.3f}  "
                f"{fmt(action[t]):32s} {float(reward[t]):6.2f}"
            )


if __name__ == "__main__":
    main()
