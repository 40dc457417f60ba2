"""Critic check: a run's learned Q values against the discounted returns its policy gets.

For a run directory of recipes/train.py: rebuilds env and networks from its ``config.yaml``,
loads its checkpoint, rolls out one episode per task with the policy's mean action (as the
evaluation does) and one with sampled actions (as training acts), and compares, at a few steps
t of each episode, the critics' Q(s_t, a_t) (the mean of the twin critics) with the discounted
return from t:

    G_t = sum_{k=t}^{T-1} γ^(k-t) r_k + γ^(T-t) Q(s_T, π(s_T))

(the episode ends at T = max_episode_steps by truncation, where training bootstraps). Training
also adds -α log π to each target (the soft Q): the table shows that term's size too. A Q that
tracks G_t within a few percent, on the reward's scale, rules out a sign, key or discount error
in the critic update; a large gap points at one.

    python benchmarks/q_check.py runs/single_task/<preset>/<run>          # every task of the run
    python benchmarks/q_check.py runs/<run> --steps 0 50 100 --json out.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from run_loading import load_run
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ptsl_torchrl import keys


@torch.no_grad()
def q_values(loss, td: TensorDict) -> torch.Tensor:
    """Mean of the twin critics' Q(s, a) for the observation, task id and action in ``td``."""
    values = []
    for params in loss.qvalue_network_params.unbind(0):
        with params.to_module(loss.qvalue_network):
            values.append(loss.qvalue_network(td.clone())[keys.STATE_ACTION_VALUE].squeeze(-1))
    return torch.stack(values).mean(0)


@torch.no_grad()
def check(run_dir: Path, steps: list[int], seed: int = 0) -> dict:
    run = load_run(run_dir)
    cfg, names, env, actor, loss = run.cfg, run.names, run.env, run.actor, run.loss
    gamma, horizon = float(cfg.algo.gamma), int(cfg.env.max_episode_steps)
    torch.manual_seed(seed)
    alpha = loss.log_alpha.detach().exp().reshape(-1)  # one per task
    out = {"run": str(run_dir), "env_steps": run.env_steps, "tasks": {}}
    for mode, exploration in (
        ("mean", ExplorationType.DETERMINISTIC),
        ("sampled", ExplorationType.RANDOM),
    ):
        with set_exploration_type(exploration):
            td = env.rollout(horizon, actor, break_when_any_done=False)
            last = td[:, -1]["next"].select(keys.OBSERVATION, keys.TASK_ID).clone()
            actor(last)  # the policy's action at s_T, same exploration as the rollout
        with set_exploration_type(ExplorationType.RANDOM):
            log_prob = actor.get_dist(td.clone()).log_prob(td[keys.ACTION])
        rewards = td[keys.NEXT, keys.REWARD].squeeze(-1)  # (tasks, T)
        q = q_values(loss, td)  # (tasks, T)
        returns = torch.zeros_like(rewards)
        running = q_values(loss, last)
        for t in reversed(range(horizon)):
            running = rewards[:, t] + gamma * running
            returns[:, t] = running
        for i, name in enumerate(names):
            rows = out["tasks"].setdefault(name, {})
            rows[mode] = {
                "success": bool(td[keys.NEXT, keys.SUCCESS][i].any()),
                "return": float(rewards[i].sum()),
                "reward_range": [float(rewards[i].min()), float(rewards[i].max())],
                "mean_log_prob": float(log_prob[i].mean()),
                "alpha": float(alpha[i]),
                "steps": {str(t): {"Q": float(q[i, t]), "G": float(returns[i, t])} for t in steps},
            }
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 50, 100, 140])
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampled actions")
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = parser.parse_args()
    result = check(args.run_dir, args.steps, args.seed)
    print(f"{result['run']}: checkpoint at env step {result['env_steps']}")
    print(f"{'task':26s} {'actions':8s} {'success':>7s} {'return':>8s} {'reward':>12s}  Q / G at t")
    for name, modes in result["tasks"].items():
        for mode, row in modes.items():
            lo, hi = row["reward_range"]
            cells = "  ".join(
                f"t={t}: {v['Q']:.0f}/{v['G']:.0f} ({v['Q'] / v['G'] - 1:+.0%})"
                if v["G"]
                else f"t={t}: {v['Q']:.0f}/0"
                for t, v in row["steps"].items()
            )
            print(
                f"{name:26s} {mode:8s} {row['success']!s:>7s} {row['return']:8.0f} "
                f"{lo:5.1f}-{hi:5.1f}  {cells}"
            )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
