"""Sweeps (``recipes/train.py -m``): where each job writes, and requeueing under submitit.

* The ``if_sweep`` config resolver: ``${if_sweep:A,B}`` is ``A`` in a job of a Hydra multirun
  (any launcher: basic, submitit, ray) and ``B`` otherwise. ``configs/config.yaml`` uses it to
  put every job's run dir in the sweep's folder (``<sweep_dir>/<run_name>``), to name the wandb
  group after the sweep and to make sweep jobs ``resume: auto``; a single run keeps
  ``runs/<run_name>`` and refuses an existing run dir.
* :func:`requeue_after_stop`: a run stopped by submitit's preemption signal (SIGUSR2, sent by
  SLURM before the time limit or by submitit's local controller before its timeout) has written
  its checkpoint at the end of its episode (:class:`~ptsl_torchrl.signals.GracefulStop`); then
  submitit's own handler of that signal runs, which calls the Hydra launcher's ``checkpoint()``
  and requeues the job. The requeued job runs the same overrides, and ``resume: auto``
  continues the run from that checkpoint.
"""

from __future__ import annotations

import os
import signal
from typing import Any

from omegaconf import OmegaConf

__all__ = ["in_sweep", "register_resolvers", "requeue_after_stop", "sweep_job_overrides"]


def in_sweep(root: Any = None) -> bool:
    """Whether the config being resolved belongs to a Hydra multirun (``-m``).

    ``root`` is the config's root: while Hydra composes, it still holds ``hydra.mode``; a job's
    config (without its ``hydra`` node) is read from Hydra's global config of the running job.
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    mode = OmegaConf.select(root, "hydra.mode", default=None) if root is not None else None
    if mode is None and HydraConfig.initialized():
        mode = HydraConfig.get().mode
    return mode == RunMode.MULTIRUN


def _if_sweep(in_a_sweep: Any, otherwise: Any, *, _root_: Any) -> Any:
    return in_a_sweep if in_sweep(_root_) else otherwise


def register_resolvers() -> None:
    """Register ``if_sweep`` (done on import of :mod:`ptsl_torchrl.config`)."""
    if not OmegaConf.has_resolver("if_sweep"):
        OmegaConf.register_new_resolver("if_sweep", _if_sweep)


def sweep_job_overrides(sweep_name: str, sweep_dir: str) -> list[str]:
    """The overrides that make a single run (no ``-m``) a job of the sweep ``sweep_name`` in
    ``sweep_dir``, exactly as a multirun job gets them from ``configs/config.yaml``: its run dir
    in the sweep's folder, the sweep as wandb group and ``resume=auto`` (for launchers that
    start each job as its own run, such as ``scripts/ray_sweep.py``)."""
    return [
        f"sweep_name={sweep_name}",
        f"sweep_dir={sweep_dir}",
        "run_dir=${sweep_dir}/${run_name}",
        "logger.group=${sweep_name}",
        "resume=auto",
    ]


def requeue_after_stop(signal_name: str) -> None:
    """Hand a run stopped (with its checkpoint) by submitit's preemption signal over to
    submitit, which requeues the job; returns (doing nothing) outside a submitit job or for
    another signal.

    Submitit installs its handler of that signal when the job starts; ``GracefulStop`` replaced
    it during training and put it back on exit, so it is the current handler here. Calling it
    is what the signal would have done without ``GracefulStop``: it calls the launcher's
    ``checkpoint()`` (which resubmits the same job), requeues the job (``scontrol requeue`` on
    SLURM, a restart by the local controller) and exits; or, once the job has used up its
    ``max_num_timeout`` requeues, ends it with an error.
    """
    if "SUBMITIT_FOLDER" not in os.environ:  # set by submitit's job runner only
        return
    from submitit.core.job_environment import SignalHandler

    # submitit's preemption signal: SIG + $SUBMITIT_PREEMPT_SIGNAL (documented; default USR2)
    preempt = getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"), None)
    if preempt is None:
        return
    if signal_name != preempt.name:
        return  # SIGTERM / SIGINT: a stop asked for, not a preemption
    handler = signal.getsignal(preempt)
    if isinstance(getattr(handler, "__self__", None), SignalHandler):
        handler(preempt, None)
