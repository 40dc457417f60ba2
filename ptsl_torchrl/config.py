"""Checks of a training config that run before any env, network or file is made.

Every key of every section is checked against the keys this module knows (:data:`SCHEMA`),
including keys added with Hydra's ``+key=value``, and every value against its type and range.
The first problem raises :class:`ConfigError`, whose message names the key and what is allowed.
"""

from __future__ import annotations

import difflib
import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from ptsl_torchrl.sweeps import register_resolvers

register_resolvers()  # ${if_sweep:...} in configs/config.yaml

__all__ = ["SCHEMA", "ConfigError", "validate_config"]


class ConfigError(ValueError):
    """An invalid config key or value; the message says which and what is allowed."""


Check = Callable[[str, Any], None]


# ---- value checks: each takes the key's full name and its value
def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def positive_int(name: str, value: object) -> None:
    if not _is_int(value) or value <= 0:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")


def non_negative_int(name: str, value: object) -> None:
    if not _is_int(value) or value < 0:
        raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def positive_number(name: str, value: object) -> None:
    if not _number(name, value) > 0:
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def unit_interval(name: str, value: object) -> None:
    if not 0 < _number(name, value) <= 1:
        raise ConfigError(f"{name} must be in (0, 1], got {value!r}")


def boolean(name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} must be true or false, got {value!r}")


def text(name: str, value: object) -> None:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{name} must be a non-empty string, got {value!r}")


def optional(check: Check) -> Check:
    def run(name: str, value: object) -> None:
        if value is not None:
            check(name, value)

    return run


def choice(*allowed: object) -> Check:
    def run(name: str, value: object) -> None:
        if isinstance(value, bool) or value not in allowed:
            raise ConfigError(f"{name}={value!r} is not allowed: expected one of {list(allowed)}")

    return run


def choice_of(get_allowed: Callable[[], Sequence[str]]) -> Check:
    """A choice whose allowed values are read from the library when the check runs."""

    def run(name: str, value: object) -> None:
        choice(*get_allowed())(name, value)

    return run


def seed(name: str, value: object) -> None:
    if not _is_int(value) or not 0 <= value < 2**32:
        raise ConfigError(f"{name} must be an integer in [0, 2**32), got {value!r}")


def device(name: str, value: object) -> None:
    import torch

    text(name, value)
    try:
        dev = torch.device(value)
    except (RuntimeError, ValueError):
        raise ConfigError(
            f"{name}={value!r} is not a device: expected 'cpu', 'cuda' or 'cuda:N'"
        ) from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"{name}={value!r} is not supported: expected 'cpu', 'cuda' or 'cuda:N'")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"{name}={value!r} but no CUDA device is available here (torch "
                f"{torch.__version__}); use device=cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(
                f"{name}={value!r} but this machine has {torch.cuda.device_count()} CUDA "
                f"device(s): cuda:0 to cuda:{torch.cuda.device_count() - 1}"
            )


def target_entropy(name: str, value: object) -> None:
    if value != "auto":
        try:
            _number(name, value)
        except ConfigError:
            raise ConfigError(f"{name} must be 'auto' or a finite number, got {value!r}") from None


def resume(name: str, value: object) -> None:
    if not isinstance(value, bool) and not (isinstance(value, str) and value):
        raise ConfigError(f"{name} must be true, false, auto or a checkpoint path, got {value!r}")


def benchmark(name: str, value: object) -> None:
    from ptsl_torchrl.envs import benchmark_task_names

    try:
        benchmark_task_names(_plain(value))
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{name}: {err}") from None


def _samplers() -> Sequence[str]:
    from ptsl_torchrl.data import SAMPLERS

    return SAMPLERS


def _storages() -> Sequence[str]:
    from ptsl_torchrl.data import STORAGES

    return STORAGES


def _collector_kinds() -> Sequence[str]:
    from ptsl_torchrl.data import COLLECTOR_KINDS

    return COLLECTOR_KINDS


def _orders() -> Sequence[str]:
    from ptsl_torchrl.update import ORDERS

    return ORDERS


def _protocols() -> Sequence[str]:
    from ptsl_torchrl.evaluation import PROTOCOLS

    return PROTOCOLS


def _env_constant(attr: str) -> Callable[[], Sequence[str]]:
    def get() -> Sequence[str]:
        from ptsl_torchrl.envs import metaworld

        return getattr(metaworld, attr)

    return get


#: Every key of the training config, with its check. ``model`` is checked against the
#: keyword arguments of its architecture's builder instead (:func:`_check_model`).
SCHEMA: dict[str, Any] = {
    "preset": text,
    "seed": seed,
    "device": device,
    "total_steps": positive_int,
    "eval_every": non_negative_int,
    "checkpoint_every": non_negative_int,
    "eval_episodes": optional(positive_int),
    "resume": resume,
    "time_budget_s": optional(positive_number),
    "stop_at_success": optional(unit_interval),
    "progress": boolean,
    "threads": optional(positive_int),
    "run_name": text,
    "run_dir": text,
    "sweep_name": optional(text),
    "sweep_dir": optional(text),
    "env": {
        "name": text,
        "benchmark": benchmark,
        "protocol": choice_of(_protocols),
        "goals": choice_of(_env_constant("GOAL_MODES")),
        "max_episode_steps": positive_int,
        "reward_function_version": choice_of(_env_constant("REWARD_FUNCTION_VERSIONS")),
        "one_hot": boolean,
        "normalize_reward": boolean,
        "vector_strategy": choice_of(_env_constant("VECTOR_STRATEGIES")),
    },
    "algo": {
        "gamma": unit_interval,
        "tau": unit_interval,
        "tau_encoder": unit_interval,
        "actor_lr": positive_number,
        "critic_lr": positive_number,
        "alpha_lr": positive_number,
        "alpha_init": positive_number,
        "alpha_loss_form": choice("alpha", "log_alpha"),
        "target_entropy": target_entropy,
        "loss_function": choice("l1", "l2", "smooth_l1"),
        "update_order": choice_of(_orders),
        "batch_size": positive_int,
        "buffer_size": positive_int,
        "buffer_storage": choice_of(_storages),
        "sampler": choice_of(_samplers),
        "init_random_steps": non_negative_int,
        "random_phase_burst": boolean,
        "utd_ratio": positive_number,
        "env_steps_per_batch": positive_int,
        "compile": boolean,
        "cudagraphs": boolean,
        "compile_warmup": non_negative_int,
    },
    "collector": {
        "kind": choice_of(_collector_kinds),
        "num_workers": positive_int,
        "weight_sync_every": positive_int,
    },
    "logger": {
        "backend": choice("wandb", "csv"),
        "mode": choice("offline", "online"),
        "project": text,
        "entity": optional(text),
        "group": optional(text),
        "log_every": positive_int,
    },
    "model": None,
}


def _plain(value: Any) -> Any:
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _unknown(section: str, key: str, allowed: Sequence[str]) -> ConfigError:
    name = f"{section}.{key}" if section else key
    close = difflib.get_close_matches(key, allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"unknown config key {name!r}{hint}: allowed are {sorted(allowed)}")


def _check_section(section: str, node: Mapping[str, Any], schema: Mapping[str, Any]) -> None:
    for key in node:
        if key not in schema:
            raise _unknown(section, str(key), list(schema))
    for key, check in schema.items():
        name = f"{section}.{key}" if section else key
        if key not in node:
            raise ConfigError(f"config key {name!r} is missing")
        if isinstance(check, dict):
            if not isinstance(node[key], Mapping):
                raise ConfigError(f"{name} must be a config group, got {node[key]!r}")
            _check_section(name, node[key], check)
        elif check is not None:
            check(name, node[key])


def _check_model(model: Mapping[str, Any], task_names: Sequence[str]) -> None:
    from ptsl_torchrl.models import ARCHS
    from ptsl_torchrl.modules.ptsl import RESIDUALS

    if not isinstance(model, Mapping):
        raise ConfigError(f"model must be a config group, got {model!r}")
    arch = model.get("arch")
    choice(*sorted(ARCHS))("model.arch", arch)
    params = inspect.signature(ARCHS[arch]).parameters
    runtime = {"num_tasks", "observation_dim", "action_dim", "task_names"}
    accepted = [k for k in params if k not in runtime]
    for key in model:
        if key != "arch" and key not in accepted:
            raise _unknown(f"model ({arch})", str(key), accepted)
    for key, value in model.items():
        if key == "arch":
            continue
        name = f"model.{key}"
        default = params[key].default
        if key == "residual":
            choice(*RESIDUALS)(name, value)
        elif key == "task_embeddings_path":
            optional(text)(name, value)
        elif isinstance(default, bool):
            boolean(name, value)
        elif _is_int(default):
            positive_int(name, value)
        elif isinstance(default, float):
            positive_number(name, value)
    hidden, ptsl_dim = model.get("hidden_dim"), model.get("ptsl_dim")
    if hidden is not None and ptsl_dim is not None and ptsl_dim >= hidden:
        raise ConfigError(
            f"model.ptsl_dim (D={ptsl_dim}) must be smaller than model.hidden_dim "
            f"(H={hidden}): the task-specific layers are a low-rank projection"
        )
    path = model.get("task_embeddings_path")
    if path is not None:
        _check_embeddings(path, task_names)


def _check_embeddings(path: str, task_names: Sequence[str]) -> None:
    """The file loads for these tasks (the loader also rejects NaN and inf)."""
    from ptsl_torchrl.modules.task_embeddings import load_task_embeddings

    if not Path(path).is_file():
        raise ConfigError(f"model.task_embeddings_path: no such file {path!r}")
    try:
        load_task_embeddings(task_names, path)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"model.task_embeddings_path: {err}") from None


def validate_config(cfg: DictConfig) -> list[str]:
    """Raise :class:`ConfigError` on the first unknown key or invalid value of a
    ``recipes/train.py`` config; returns the benchmark's task names.

    Checks every key and value of every section (:data:`SCHEMA`): the env (benchmark / task
    names, goals, episode length, protocol), the model (architecture name, keyword names and
    values of its builder, D < H for PTSL, the embedding file and its contents), the algorithm
    (finite positive rates, batch size divisible by T for task-balanced batches, CUDA graphs only
    on a CUDA device), the collector (1 <= num_workers <= T), the device,
    seed and threads, and the schedule (checkpoints at episode boundaries, so that a resumed
    run continues exactly).
    """
    import torch

    from ptsl_torchrl.envs import benchmark_task_names
    from ptsl_torchrl.envs.metaworld import MAX_PATH_LENGTH

    node = {k: v for k, v in cfg.items() if k != "hydra"}
    _check_section("", node, SCHEMA)
    env, algo = cfg.env, cfg.algo
    names = list(benchmark_task_names(_plain(env.benchmark)))
    num_tasks = len(names)
    _check_model(_plain(cfg.model), names)
    if env.max_episode_steps > MAX_PATH_LENGTH:
        raise ConfigError(
            f"env.max_episode_steps must be <= {MAX_PATH_LENGTH}, got {env.max_episode_steps}"
        )
    if algo.sampler == "task_balanced" and algo.batch_size % num_tasks:
        raise ConfigError(
            f"algo.batch_size={algo.batch_size} is not divisible by the number of tasks "
            f"({num_tasks}), which task-balanced batches need"
        )
    if algo.cudagraphs and torch.device(cfg.device).type != "cuda":
        raise ConfigError(
            f"algo.cudagraphs=true needs device=cuda (CUDA graphs record CUDA kernels), got "
            f"device={cfg.device!r}: use algo.cudagraphs=false, or algo.compile=true alone"
        )
    if algo.buffer_size < num_tasks:
        raise ConfigError(f"algo.buffer_size must be >= the number of tasks ({num_tasks})")
    collector = cfg.collector
    if collector.kind == "async" and collector.num_workers > num_tasks:
        raise ConfigError(
            f"collector.num_workers={collector.num_workers} must be at most the number of tasks "
            f"({num_tasks}): every worker steps a share of at least one task"
        )
    steps = algo.env_steps_per_batch
    for name, value in (
        ("eval_every", cfg.eval_every),
        ("checkpoint_every", cfg.checkpoint_every),
        ("total_steps", cfg.total_steps),
        ("algo.init_random_steps", algo.init_random_steps),
    ):
        if value % steps:
            raise ConfigError(
                f"{name}={value} must be a multiple of algo.env_steps_per_batch={steps}"
            )
    if cfg.checkpoint_every and cfg.checkpoint_every % env.max_episode_steps:
        raise ConfigError(
            f"checkpoint_every={cfg.checkpoint_every} must be a multiple of "
            f"env.max_episode_steps={env.max_episode_steps}: checkpoints are taken at episode "
            "boundaries so that a resumed run continues exactly"
        )
    if cfg.stop_at_success is not None and not cfg.eval_every:
        raise ConfigError(
            f"stop_at_success={cfg.stop_at_success} needs evaluations: set eval_every > 0"
        )
    for key in ("run_name", "sweep_name"):
        if cfg[key] is not None and "/" in cfg[key]:
            raise ConfigError(f"{key} must not contain '/', got {cfg[key]!r}")
    return names
