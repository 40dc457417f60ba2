"""Train a multi-task SAC agent (any architecture) on Meta-World MT10/MT50.

    python recipes/train.py +experiment=care_ptsl_mt10_paper seed=3
    python recipes/train.py env=mt10 model=mtsac total_steps=20_000 logger=csv
    python recipes/train.py +experiment=care_ptsl_mt10_paper resume=true   # continue the run

Reads top to bottom: validate config -> env -> modules -> loss -> optimizers -> buffer ->
collector -> logger -> (resume) -> loop (collect, update, evaluate, checkpoint).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from ptsl_torchrl.builders import make_agent, make_envs
from ptsl_torchrl.checkpoint import get_rng_state, load_checkpoint, save_checkpoint, set_rng_state
from ptsl_torchrl.config import ConfigError, validate_config
from ptsl_torchrl.data import make_collector, make_replay_buffer
from ptsl_torchrl.evaluation import default_episodes, evaluate, metrics_to_log
from ptsl_torchrl.logging import make_loggers
from ptsl_torchrl.runinfo import run_environment
from ptsl_torchrl.targets import make_target_updater
from ptsl_torchrl.update import make_sac_optimizers, make_sac_update


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept as it was."""


def train(cfg: DictConfig) -> dict[str, Any]:
    """Run (or resume) one training run; returns the final metrics."""
    # ---- config: every check runs before any env or network is built
    validate_config(cfg)
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    resume_from = _resume_path(cfg, ckpt_path)
    if threads := cfg.get("threads"):
        torch.set_num_threads(int(threads))
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    env_cfg, algo = cfg.env, cfg.algo

    # ---- envs: the training env and a separate eval env with the same goals
    train_env, eval_env = make_envs(cfg)
    task_names = train_env.base_env.task_names
    num_tasks = len(task_names)

    # ---- modules (actor, twin critics) and loss (targets, per-task α); optimizers; targets
    actor, loss = make_agent(cfg, train_env)
    target_updater = make_target_updater(loss, tau=algo.tau, tau_encoder=algo.tau_encoder)
    optimizers = make_sac_optimizers(
        loss, actor_lr=algo.actor_lr, critic_lr=algo.critic_lr, alpha_lr=algo.alpha_lr
    )
    update = make_sac_update(
        loss,
        optimizers,
        target_updater,
        order=algo.update_order,
        compile=algo.compile,
    )

    # ---- replay buffer
    replay_buffer = make_replay_buffer(
        num_tasks=num_tasks,
        capacity=algo.buffer_size,
        batch_size=algo.batch_size,
        sampler=algo.sampler,
        storage=algo.buffer_storage,
        scratch_dir=str(run_dir / "buffer") if algo.buffer_storage == "memmap" else None,
        device=device,
    )

    # ---- resume: restore everything before the collector takes its first step
    counters = {"env_steps": 0, "updates": 0, "updates_owed": 0.0, "wandb_id": None}
    if resume_from is not None:
        state = load_checkpoint(resume_from)
        loss.load_state_dict(state["loss"])
        optimizers.load_state_dict(state["optimizers"])
        target_updater.load_state_dict(state["target_updater"])
        replay_buffer.load_state_dict(state["replay_buffer"])
        train_env.base_env.set_goal_state(state["goal_state"])
        train_env.transform.load_state_dict(state["env_transforms"])
        counters = dict(state["counters"])
        if counters["env_steps"] >= cfg.total_steps:
            raise ConfigError(
                f"the run in {run_dir} already reached total_steps={cfg.total_steps}; raise "
                "total_steps to continue it"
            )

    # ---- logger: CSV always, wandb (offline by default) when configured
    meta = {
        "run_name": cfg.run_name,
        "method": cfg.preset,
        "arch": cfg.model.arch,
        "benchmark": env_cfg.benchmark if isinstance(env_cfg.benchmark, str) else "custom",
        "protocol": env_cfg.protocol,
        "seed": cfg.seed,
        "task_names": task_names,
        **run_environment(),
    }
    loggers, counters["wandb_id"] = make_loggers(
        cfg.logger,
        run_name=cfg.run_name,
        run_dir=run_dir,
        config=OmegaConf.to_container(cfg, resolve=True),
        meta=meta,
        wandb_id=counters["wandb_id"],
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run_meta.json").write_text(json.dumps(meta, indent=2))
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))

    def log(metrics: dict[str, float], step: int) -> None:
        for logger in loggers:
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=step)

    # ---- collector: random actions first, then the actor (grouped fast path when acting)
    steps_per_batch = algo.env_steps_per_batch
    done_steps = counters["env_steps"]
    collector = make_collector(
        train_env,
        actor,
        frames_per_batch=num_tasks * steps_per_batch,
        total_frames=num_tasks * (cfg.total_steps - done_steps),
        init_random_frames=num_tasks * max(0, algo.init_random_steps - done_steps),
        device=device,
    )
    if resume_from is not None:
        set_rng_state(state["rng"])  # after every construction that draws random numbers

    eval_episodes = cfg.eval_episodes or default_episodes(env_cfg.protocol)

    def run_eval(step: int) -> float:
        result = evaluate(
            actor, eval_env, episodes=eval_episodes, max_episode_steps=env_cfg.max_episode_steps
        )
        log({**metrics_to_log(result, task_names), "train/frames": step * num_tasks}, step)
        return result["success_rate"]

    def checkpoint(step: int) -> None:
        save_checkpoint(
            {
                "loss": loss.state_dict(),
                "optimizers": optimizers.state_dict(),
                "target_updater": target_updater.state_dict(),
                "replay_buffer": replay_buffer.state_dict(),
                "goal_state": train_env.base_env.get_goal_state(),
                "env_transforms": train_env.transform.state_dict(),
                "rng": get_rng_state(),
                "counters": {**counters, "env_steps": step, "updates_owed": updates_owed},
            },
            ckpt_path,
        )

    # ---- loop
    last_success = float("nan")
    if done_steps == 0 and cfg.eval_every:
        last_success = run_eval(0)  # the untrained policy comes first on every curve
    bar = tqdm(
        total=cfg.total_steps,
        initial=done_steps,
        disable=not cfg.progress,
        unit="step",
        desc=cfg.run_name,
    )
    updates_owed = float(counters.get("updates_owed", 0.0))  # fractional updates carried over
    train_metrics: dict[str, float] = {}
    start, start_step = time.perf_counter(), done_steps
    budget = cfg.get("time_budget_s")
    step = done_steps
    for batch in collector:
        replay_buffer.extend(batch)
        step += steps_per_batch
        counters["env_steps"] = step

        # one update per vector-env step (utd_ratio), once the random phase is over
        if step > algo.init_random_steps:
            updates_owed += steps_per_batch * algo.utd_ratio
            if algo.random_phase_burst and step - steps_per_batch <= algo.init_random_steps:
                updates_owed += algo.init_random_steps
            n_updates = math.floor(updates_owed)
            updates_owed -= n_updates
            for _ in range(n_updates):
                out = update(replay_buffer.sample())
            if n_updates:
                counters["updates"] += n_updates
                train_metrics = _check_finite(out, step, ckpt_path)

        if train_metrics and step % cfg.logger.log_every < steps_per_batch:
            sps = (step - start_step) / (time.perf_counter() - start)
            episode_success = batch["next", "success"].float().mean().item()
            log(
                {
                    **train_metrics,
                    "train/step_success": episode_success,
                    "train/updates": counters["updates"],
                    "train/frames": step * num_tasks,
                    "time/sps": sps,
                },
                step,
            )
        out_of_time = budget is not None and time.perf_counter() - start > budget
        if (cfg.eval_every and step % cfg.eval_every == 0) or (out_of_time and cfg.eval_every):
            last_success = run_eval(step)
        if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
            checkpoint(step)
            if cfg.halt_after_step is not None and step >= cfg.halt_after_step:
                break
        if out_of_time:
            break
        bar.update(steps_per_batch)
        bar.set_postfix(
            frames=step * num_tasks,
            success=f"{last_success:.2f}",
            sps=f"{(step - start_step) / (time.perf_counter() - start):.0f}",
        )
    bar.close()
    collector.shutdown()
    eval_env.close()
    for logger in loggers:
        _finish(logger)
    return {
        "env_steps": step,
        "updates": counters["updates"],
        "eval/success_rate": last_success,
        **train_metrics,
        "loss": loss,
    }


def _resume_path(cfg: DictConfig, ckpt_path: Path) -> Path | None:
    """Which checkpoint to resume from; refuses to overwrite an existing run silently."""
    resume = cfg.resume
    if resume is True or resume == "true":
        if not ckpt_path.is_file():
            raise ConfigError(f"resume=true but there is no checkpoint at {ckpt_path}")
        return ckpt_path
    if resume in (False, None, "false"):
        if ckpt_path.is_file():
            raise ConfigError(
                f"{ckpt_path} exists: pass resume=true to continue that run, or choose another "
                "run_name / run_dir (nothing was overwritten)"
            )
        return None
    path = Path(str(resume))
    if not path.is_file():
        raise ConfigError(f"resume={resume!r}: no checkpoint file there")
    return path


def _check_finite(out, step: int, ckpt_path: Path) -> dict[str, float]:
    metrics = {}
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        if key in out:
            metrics[f"train/{key}"] = out[key].float().mean().item()
    bad = {k: v for k, v in metrics.items() if k.startswith("train/loss") and not math.isfinite(v)}
    if bad:
        raise NonFiniteLossError(
            f"non-finite loss at env step {step}: {bad}. Stopping; the last good checkpoint "
            f"({ckpt_path}) was left untouched."
        )
    return metrics


def _finish(logger) -> None:
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "finish"):
        experiment.finish()


@hydra.main(version_base="1.3", config_path="../configs", config_name="config")
def main(cfg: DictConfig) -> None:
    metrics = train(cfg)
    print(
        f"done: {metrics['env_steps']} env steps per task, {metrics['updates']} updates, "
        f"last eval success {metrics['eval/success_rate']:.3f}"
    )


if __name__ == "__main__":
    main()
