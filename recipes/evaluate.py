"""Evaluate a saved checkpoint of recipes/train.py on a fresh eval env.

    python recipes/evaluate.py runs/<run_name>                      # the run's own protocol
    python recipes/evaluate.py runs/<run_name> --protocol mwplus    # all 50 goals of each task
    python recipes/evaluate.py runs/<run_name> --checkpoint other.pt --episodes 5

Rebuilds env and networks from ``<run_dir>/config.yaml``, loads the checkpoint (weights only:
no pickled code runs), runs deterministic episodes and prints per-task success and return.
Results are also written to ``<run_dir>/eval_<protocol>.json``. The config and the checkpoint
are checked before any env is built; a problem is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ptsl_torchrl.builders import make_agent, make_envs
from ptsl_torchrl.checkpoint import CheckpointError, atomic_write_text, load_checkpoint
from ptsl_torchrl.config import ConfigError, device, validate_config
from ptsl_torchrl.evaluation import PROTOCOLS, default_episodes, evaluate


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path, help="a run directory written by recipes/train.py")
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: run_dir's")
    parser.add_argument("--protocol", choices=PROTOCOLS, default=None, help="default: the run's")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per task")
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)

    try:
        cfg, state = _checked_inputs(args)
    except (ConfigError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    protocol = args.protocol or cfg.env.protocol
    ckpt_path = args.checkpoint or args.run_dir / "checkpoint.pt"

    _, eval_env = make_envs(cfg, protocol=protocol, train=False)
    actor, loss = make_agent(cfg, eval_env)
    loss.load_state_dict(state["loss"])

    episodes = args.episodes or default_episodes(protocol)
    result = evaluate(
        actor, eval_env, episodes=episodes, max_episode_steps=cfg.env.max_episode_steps
    )
    eval_env.close()
    names = eval_env.base_env.task_names
    step = int(state["counters"]["env_steps"])
    print(f"{args.run_dir.name}: step {step}, protocol {protocol}, {episodes} episode(s)/task")
    print(f"{'task':28s} {'success':>8s} {'return':>10s}")
    for i, name in enumerate(names):
        print(f"{name:28s} {float(result['success'][i]):8.3f} {float(result['return'][i]):10.1f}")
    print(f"{'mean':28s} {result['success_rate']:8.3f} {float(result['return'].mean()):10.1f}")
    out = {
        "checkpoint": str(ckpt_path),
        "env_steps": step,
        "protocol": protocol,
        "episodes_per_task": episodes,
        "success_rate": result["success_rate"],
        "success": dict(zip(names, result["success"].tolist(), strict=True)),
        "return": dict(zip(names, result["return"].tolist(), strict=True)),
    }
    atomic_write_text(args.run_dir / f"eval_{protocol}.json", json.dumps(out, indent=2))
    return 0


def _checked_inputs(args: argparse.Namespace):
    """The run's config and checkpoint, both checked; raises before anything is built."""
    config_path = args.run_dir / "config.yaml"
    ckpt_path = args.checkpoint or args.run_dir / "checkpoint.pt"
    if not config_path.is_file():
        raise ConfigError(f"{config_path} does not exist: is {args.run_dir} a training run dir?")
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {args.episodes}")
    try:
        cfg = OmegaConf.load(config_path)
    except (OmegaConfBaseException, OSError, ValueError) as err:
        raise ConfigError(f"{config_path} cannot be read: {err}") from None
    if args.device:
        device("--device", args.device)
        cfg.device = args.device
    if "collector" not in cfg:  # a run written before the collector group: it was serial
        cfg.collector = {"kind": "serial", "num_workers": 1, "weight_sync_every": 1}
    task_names = validate_config(cfg)
    state = load_checkpoint(ckpt_path, required=("format", "run", "loss", "counters"))
    run = state["run"]
    model = OmegaConf.to_container(cfg.model, resolve=True)
    if run.get("model") != model or list(run.get("task_names", [])) != task_names:
        raise CheckpointError(
            f"{ckpt_path} does not belong to the run in {args.run_dir}: it holds model "
            f"{run.get('model')} on {len(run.get('task_names', []))} tasks, the run's config "
            f"has {model} on {len(task_names)}"
        )
    return cfg, state


if __name__ == "__main__":
    sys.exit(main())
