"""Train a multi-task SAC agent (any architecture) on Meta-World MT10/MT50.

    python recipes/train.py +experiment=care_ptsl_mt10_paper seed=3
    python recipes/train.py env=mt10 model=mtsac total_steps=20_000 logger=csv
    python recipes/train.py +experiment=care_ptsl_mt10_paper resume=true   # continue the run

Reads top to bottom: check the config (and the checkpoint to resume) -> env -> modules -> loss ->
optimizers -> buffer -> logger -> the run's state (restored on resume) -> collector -> loop
(collect, update, log, evaluate, checkpoint).

A bad key or value stops with one line and exit code 2 before any env, network or file is made.
SIGINT, SIGTERM and SIGUSR2 stop the run at the end of the current episode with a checkpoint;
``resume=true`` continues it exactly (``resume=auto``: continue if there is a checkpoint, else
start). In a submitit job, SIGUSR2 then requeues the job, which continues from that checkpoint.
``collector=async`` steps the envs in worker processes (``collector.num_workers``) while the
updates run; a worker that fails stops the run with a checkpoint and exit code 1. A sweep (-m)
writes each job's run into sweeps/<sweep_name>/<run_name>:

    python recipes/train.py -m +experiment=care_ptsl_mt10_mwplus,mtsac_matched_mt10_mwplus seed=1,2
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl import timeit
from tqdm import tqdm

from ptsl_torchrl.builders import make_agent, make_envs, make_worker_env_fns
from ptsl_torchrl.checkpoint import (
    CheckpointError,
    atomic_write_text,
    get_rng_state,
    load_checkpoint,
    remove_stale_temp_files,
    save_checkpoint,
    set_rng_state,
)
from ptsl_torchrl.config import ConfigError, validate_config
from ptsl_torchrl.data import (
    CollectorWorkerError,
    make_collector,
    make_replay_buffer,
    split_tasks,
)
from ptsl_torchrl.evaluation import default_episodes, evaluate, metrics_to_log
from ptsl_torchrl.logging import RunLogger, make_loggers, truncate_csv_logs
from ptsl_torchrl.protocols import protocol_of
from ptsl_torchrl.run_state import BufferState, CollectorState, EnvState, WorkerEnvState
from ptsl_torchrl.runinfo import run_environment
from ptsl_torchrl.signals import GracefulStop
from ptsl_torchrl.sweeps import requeue_after_stop
from ptsl_torchrl.targets import make_target_updater
from ptsl_torchrl.update import make_sac_optimizers, make_sac_update

CHECKPOINT = "checkpoint.pt"
LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept as it was."""


class RunFinishedError(ConfigError):
    """The run to continue already reached total_steps."""


def train(cfg: DictConfig, *, halt_after_step: int | None = None) -> dict[str, Any]:
    """Run (or resume) one training run; returns the final metrics.

    ``halt_after_step`` stops the run right after its checkpoint at that step, as if it had been
    killed there (for resume tests).
    """
    # ---- config, run dir and checkpoint: all checked before any env, network or file is made
    task_names = validate_config(cfg)
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / CHECKPOINT
    resumed = _resume_state(cfg, run_dir, ckpt_path, task_names)

    # ---- from here on, a stop signal ends the run at the next episode end, with a checkpoint
    message = (
        f"finishing the current episode (at most {cfg.env.max_episode_steps} env steps), then "
        "checkpointing"
    )
    with GracefulStop(message) as stop:
        return _run(cfg, task_names, resumed, stop, halt_after_step)


def _run(
    cfg: DictConfig,
    task_names: list[str],
    resumed: dict[str, Any] | None,
    stop: GracefulStop,
    halt_after_step: int | None,
) -> dict[str, Any]:
    """The run itself, once :func:`train` has checked everything (reads top to bottom)."""
    num_tasks = len(task_names)
    run_dir = Path(cfg.run_dir)
    model = OmegaConf.to_container(cfg.model, resolve=True)
    async_collect = cfg.collector.kind == "async"
    # what a resume must match (the collector kind: an async run's envs are not in its state)
    run_info = {"model": model, "task_names": task_names, "collector": cfg.collector.kind}
    if resumed is not None:
        remove_stale_temp_files(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    env_cfg, algo = cfg.env, cfg.algo

    # ---- envs: the training env and a separate eval env with the same goals (async: the
    # training envs are built by the collector's workers, each over its share of the tasks)
    train_env, eval_env = make_envs(cfg, train=False) if async_collect else make_envs(cfg)
    eval_goals = eval_env.base_env.get_goal_state()  # every evaluation starts from these

    # ---- modules (actor, twin critics) and loss (targets, per-task α); optimizers; targets
    actor, loss = make_agent(cfg, eval_env if async_collect else train_env)
    target_updater = make_target_updater(loss, tau=algo.tau, tau_encoder=algo.tau_encoder)
    optimizers = make_sac_optimizers(
        loss,
        actor_lr=algo.actor_lr,
        critic_lr=algo.critic_lr,
        alpha_lr=algo.alpha_lr,
        compile=algo.compile,
        capturable=algo.cudagraphs,
    )
    update = make_sac_update(
        loss,
        optimizers,
        target_updater,
        order=algo.update_order,
        compile=algo.compile,
        cudagraphs=algo.cudagraphs,
        warmup=algo.compile_warmup,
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

    # ---- logger: CSV always, wandb (offline by default) when configured
    counters = {
        "env_steps": 0,
        "updates": 0,
        "updates_owed": 0.0,
        "wandb_id": None,
        "elapsed_s": 0.0,  # wall time of the loop, over every resume
    }
    logged_until = -1
    if resumed is not None:
        counters = {"elapsed_s": 0.0, **resumed["counters"]}
        logged_until = truncate_csv_logs(run_dir / "csv", counters["env_steps"])
    meta = {
        "run_name": cfg.run_name,
        "method": cfg.preset,
        "arch": cfg.model.arch,
        # MT10 / MT50, or the task list itself ("reach-v3", "reach-v3+drawer-close-v3")
        "benchmark": env_cfg.benchmark
        if isinstance(env_cfg.benchmark, str)
        else "+".join(task_names),
        "protocol": protocol_of(env_cfg, cfg.eval_episodes),  # from the settings used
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
    logger = RunLogger(loggers, skip_until=logged_until)
    atomic_write_text(run_dir / "run_meta.json", json.dumps(meta, indent=2))
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))

    # ---- the run's state: one mapping, written by checkpoint() and read back on resume
    state = {
        "loss": loss,
        "optimizers": optimizers,
        "target_updater": target_updater,
        "replay_buffer": BufferState(replay_buffer),
        "env": WorkerEnvState() if async_collect else EnvState(train_env),
    }
    if resumed is not None:
        for name, part in state.items():
            part.load_state_dict(resumed[name])

    # ---- collector: random actions first, then the actor (it resets the env: after the restore)
    steps_per_batch = algo.env_steps_per_batch
    episode = env_cfg.max_episode_steps
    done_steps = counters["env_steps"]
    if async_collect:
        # The workers start here, with the actor's (restored) weights. A resumed run's workers
        # start fresh episodes, their goal schedules advanced by the episodes already run; the
        # random phase counts from where the run is.
        slices = split_tasks(num_tasks, cfg.collector.num_workers)
        collector = make_collector(
            make_worker_env_fns(cfg, slices, skip_goals=done_steps // episode),
            actor,
            kind="async",
            frames_per_batch=num_tasks * steps_per_batch,
            total_frames=num_tasks * cfg.total_steps,
            init_random_frames=num_tasks * max(0, algo.init_random_steps - done_steps),
            task_slices=slices,
            weight_sync_every=cfg.collector.weight_sync_every,
            task_names=task_names,
        )
    else:
        collector = make_collector(
            train_env,
            actor,
            frames_per_batch=num_tasks * steps_per_batch,
            total_frames=num_tasks * cfg.total_steps,
            init_random_frames=num_tasks * algo.init_random_steps,
            device=device,
        )
    try:  # no worker process outlives the run, whatever ends it
        state["collector"] = CollectorState(collector)
        if resumed is not None:
            if async_collect:  # its frames from the counters (the checkpoint may be serial)
                saved = resumed["collector"] if resumed["run"].get("collector") == "async" else {}
                resumed["collector"] = {**saved, "frames": num_tasks * done_steps}
            state["collector"].load_state_dict(resumed["collector"])
            set_rng_state(resumed["rng"])  # after every construction that draws random numbers
        return _loop(
            cfg,
            task_names,
            stop,
            halt_after_step,
            collector=collector,
            actor=actor,
            loss=loss,
            update=update,
            replay_buffer=replay_buffer,
            eval_env=eval_env,
            eval_goals=eval_goals,
            logger=logger,
            state=state,
            counters=counters,
            run_info=run_info,
        )
    finally:
        collector.shutdown()


def _loop(
    cfg: DictConfig,
    task_names: list[str],
    stop: GracefulStop,
    halt_after_step: int | None,
    *,
    collector: Any,
    actor: torch.nn.Module,
    loss: torch.nn.Module,
    update: Any,
    replay_buffer: Any,
    eval_env: Any,
    eval_goals: Any,
    logger: RunLogger,
    state: dict[str, Any],
    counters: dict[str, Any],
    run_info: dict[str, Any],
) -> dict[str, Any]:
    """Collect, update, log, evaluate and checkpoint until total_steps (or a stop)."""
    num_tasks = len(task_names)
    ckpt_path = Path(cfg.run_dir) / CHECKPOINT
    env_cfg, algo = cfg.env, cfg.algo
    steps_per_batch = algo.env_steps_per_batch
    async_collect = cfg.collector.kind == "async"

    eval_episodes = cfg.eval_episodes or default_episodes(env_cfg.protocol)
    losses = _LossAccumulator()
    compile_s: float | None = None  # the one-time compile / graph-recording cost, once known

    def run_eval(step: int) -> float:
        eval_env.base_env.set_goal_state(eval_goals)
        result = evaluate(
            actor, eval_env, episodes=eval_episodes, max_episode_steps=env_cfg.max_episode_steps
        )
        logger.log({**metrics_to_log(result, task_names), "train/frames": step * num_tasks}, step)
        return result["success_rate"]

    saved_step = counters["env_steps"]  # the step of the checkpoint on disk (0: none yet)

    def checkpoint(step: int, updates_owed: float) -> None:
        nonlocal saved_step
        losses.check_finite(step, ckpt_path)  # never save a diverged run over a good one
        counters.update(env_steps=step, updates_owed=updates_owed, elapsed_s=elapsed())
        saved_step = step
        save_checkpoint(
            {
                "run": run_info,
                **{name: part.state_dict() for name, part in state.items()},
                "rng": get_rng_state(),
                "counters": dict(counters),
            },
            ckpt_path,
        )

    # ---- loop
    done_steps = counters["env_steps"]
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
    updates_owed = float(counters["updates_owed"])  # fractional updates carried over
    train_metrics: dict[str, float] = {}
    start, start_step = time.perf_counter(), done_steps
    elapsed_before = float(counters["elapsed_s"])

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - start

    budget = cfg.time_budget_s
    step = done_steps
    stopped_by = None
    solved = False
    episode = env_cfg.max_episode_steps
    timeit.erase()
    timeit.mark_start("time/collect")
    try:
        for batch in collector:
            timeit.mark_end("time/collect")
            with timeit("time/extend"):
                replay_buffer.extend(batch)
            step += steps_per_batch

            # one update per vector-env step (utd_ratio), once the random phase is over
            if step > algo.init_random_steps:
                updates_owed += steps_per_batch * algo.utd_ratio
                if algo.random_phase_burst and step - steps_per_batch <= algo.init_random_steps:
                    updates_owed += algo.init_random_steps
                n_updates = math.floor(updates_owed)
                updates_owed -= n_updates
                for _ in range(n_updates):
                    with timeit("time/sample"):
                        sample = replay_buffer.sample()
                    with timeit("time/update"):
                        losses.add(update(sample))
                counters["updates"] += n_updates
                if async_collect and n_updates:
                    with timeit("time/weight_sync"):
                        collector.note_updates(n_updates)  # every weight_sync_every updates
                if compile_s is None and update.compile_seconds is not None:
                    compile_s = update.compile_seconds
                    logger.log({"time/compile_s": compile_s}, step)
                    bar.write(f"compiled update ready: its first call took {compile_s:.1f} s")

            if step % cfg.logger.log_every < steps_per_batch and losses:
                train_metrics = losses.pop_means(step, ckpt_path)
                logger.log(
                    {
                        **train_metrics,
                        "train/step_success": batch["next", "success"].float().mean().item(),
                        "train/updates": counters["updates"],
                        "train/frames": step * num_tasks,
                        "time/sps": (step - start_step) / (time.perf_counter() - start),
                        "time/elapsed_s": elapsed(),
                        **timeit.todict(percall=True),  # seconds per call of each phase
                        # async: batches the fastest worker is ahead of the last round
                        **({"train/worker_lag": collector.lag} if async_collect else {}),
                    },
                    step,
                )
                timeit.erase()
            at_boundary = step % episode == 0
            # the time budget ends the run at an episode boundary, so that it can checkpoint
            out_of_time = (
                at_boundary and budget is not None and time.perf_counter() - start > budget
            )
            if cfg.eval_every and (step % cfg.eval_every == 0 or out_of_time):
                with timeit("time/eval"):
                    last_success = run_eval(step)
            solved = (
                cfg.stop_at_success is not None
                and step % cfg.eval_every == 0
                and last_success >= cfg.stop_at_success
            )
            ending = stop.signal or ((solved or out_of_time) and cfg.checkpoint_every)
            if (cfg.checkpoint_every and step % cfg.checkpoint_every == 0) or (
                ending and at_boundary
            ):
                with timeit("time/checkpoint"):
                    checkpoint(step, updates_owed)
                if halt_after_step is not None and step >= halt_after_step:
                    break
            if stop.signal and at_boundary:
                stopped_by = stop.signal.name
                break
            if out_of_time or solved:
                break
            bar.update(steps_per_batch)
            bar.set_postfix(
                frames=step * num_tasks,
                success=f"{last_success:.2f}",
                sps=f"{(step - start_step) / (time.perf_counter() - start):.0f}",
            )
            timeit.mark_start("time/collect")
        else:
            if cfg.checkpoint_every and step % cfg.checkpoint_every and step % episode == 0:
                checkpoint(step, updates_owed)  # the last steps too, when they end the run
    except CollectorWorkerError as err:
        # A worker stopped. Every round up to ``step`` is complete (in the buffer, its updates
        # done): keep that state, then stop with the worker named.
        if step > saved_step:
            checkpoint(step, updates_owed)
        raise CollectorWorkerError(
            f"{err} Checkpoint of env step {saved_step}: {ckpt_path} (continue with resume=true)."
        ) from err
    bar.close()
    eval_env.close()
    logger.finish()
    if losses:
        train_metrics = losses.pop_means(step, ckpt_path)
    return {
        "env_steps": step,
        "updates": counters["updates"],
        "eval/success_rate": last_success,
        "reached_stop_at_success": solved,
        "stopped_by": stopped_by,
        "exit_code": stop.exit_code if stopped_by else 0,
        **train_metrics,
        "time/compile_s": compile_s,
        "loss": loss,
    }


def _resume_state(
    cfg: DictConfig, run_dir: Path, ckpt_path: Path, task_names: list[str]
) -> dict[str, Any] | None:
    """The checkpoint to continue from (checked), or ``None`` for a new run; writes nothing.

    A new run needs a run dir that does not exist or is empty: an existing run is never
    touched without ``resume``. ``resume=auto`` is ``true`` where run_dir has a checkpoint, else
    ``false``.
    """
    resume = cfg.resume
    if resume == "auto":
        resume = ckpt_path.is_file()
    if resume is False:
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise ConfigError(
                f"run dir {run_dir} already exists: pass resume=true to continue that run, or "
                "choose another run_name / run_dir (nothing was changed)"
            )
        return None
    path = ckpt_path if resume is True else Path(resume)
    if resume is True and not path.is_file():
        raise ConfigError(f"resume=true but there is no checkpoint at {path}")
    state = load_checkpoint(path)
    run = state["run"]
    model = OmegaConf.to_container(cfg.model, resolve=True)  # its arch included
    if run.get("model") != model:
        raise CheckpointError(
            f"{path} was written by another architecture: model {run.get('model')}, while this "
            f"config has {model}"
        )
    if list(run.get("task_names", [])) != task_names:
        raise CheckpointError(
            f"{path} was written for the tasks {run.get('task_names')}, not {task_names}"
        )
    if run.get("collector", "serial") == "async" and cfg.collector.kind != "async":
        raise CheckpointError(
            f"{path} was written with collector=async, whose envs live in the workers and are "
            "not in the checkpoint: continue it with collector=async"
        )
    done = int(state["counters"]["env_steps"])
    if done >= cfg.total_steps:
        raise RunFinishedError(
            f"the run in {run_dir} already reached total_steps={cfg.total_steps} (it is at "
            f"{done}): raise total_steps to continue it"
        )
    return state


class _LossAccumulator:
    """Sums the update outputs on their device; read (one host sync) at log time."""

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0

    def __bool__(self) -> bool:
        return self.count > 0

    def add(self, out) -> None:
        for key in LOSS_KEYS:
            if key in out:
                value = out[key].detach().float().mean()
                self.sums[key] = self.sums[key] + value if key in self.sums else value
        self.count += 1

    def check_finite(self, step: int, ckpt_path: Path) -> None:
        if self.sums:
            total = torch.stack([self.sums[k] for k in self.sums if k.startswith("loss")]).sum()
            if not math.isfinite(total.item()):
                self.pop_means(step, ckpt_path)  # raises with the offending terms

    def pop_means(self, step: int, ckpt_path: Path) -> dict[str, float]:
        means = {f"train/{k}": (v / self.count).item() for k, v in self.sums.items()}
        self.sums, self.count = {}, 0
        bad = {k: v for k, v in means.items() if "loss" in k and not math.isfinite(v)}
        if bad:
            raise NonFiniteLossError(
                f"non-finite loss by env step {step}: {bad}. Stopping; the last good checkpoint "
                f"({ckpt_path}) was left untouched."
            )
        return means


@hydra.main(version_base="1.3", config_path="../configs", config_name="config")
def main(cfg: DictConfig) -> None:
    try:
        metrics = train(cfg)
    except (ConfigError, CheckpointError) as err:
        if isinstance(err, RunFinishedError) and cfg.resume == "auto":
            print(f"nothing to do: {err}")  # a re-launched sweep: this run had finished
            return
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except CollectorWorkerError as err:  # the run stopped with a checkpoint
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    if metrics["stopped_by"]:
        print(
            f"stopped by {metrics['stopped_by']} at env step {metrics['env_steps']}: checkpoint "
            f"written to {Path(cfg.run_dir) / CHECKPOINT}; continue with resume=true",
            file=sys.stderr,
        )
        requeue_after_stop(metrics["stopped_by"])  # in a submitit job: requeue it (and exit)
        sys.exit(metrics["exit_code"])
    reached = metrics["reached_stop_at_success"]
    print(
        f"done: {metrics['env_steps']} env steps per task, {metrics['updates']} updates, "
        f"last eval success {metrics['eval/success_rate']:.3f}"
        + (f" (reached stop_at_success={cfg.stop_at_success})" if reached else "")
    )


if __name__ == "__main__":
    main()
