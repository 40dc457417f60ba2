"""Run loggers: TorchRL's ``CSVLogger`` always, plus its ``WandbLogger`` when configured.

wandb runs offline by default, so a run needs no account and no network; ``wandb sync
<run_dir>/wandb/offline-run-*`` uploads it later. ``mode: online`` logs live. A resumed run
re-opens the same wandb run (same id). Metric steps are env steps per task.

A resumed run logs no step twice: :func:`truncate_csv_logs` cuts the CSV files back to the
checkpoint's step (the resumed run logs the rest again, with the same values), and
:class:`RunLogger` skips, for wandb, the steps that the interrupted run had already sent.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from torchrl.record.loggers import CSVLogger, Logger

__all__ = ["RunLogger", "make_loggers", "truncate_csv_logs"]


def make_loggers(
    cfg: DictConfig,
    *,
    run_name: str,
    run_dir: Path,
    config: dict[str, Any],
    meta: dict[str, Any],
    wandb_id: str | None = None,
) -> tuple[list[Logger], str | None]:
    """Build the run's loggers and record its config and metadata in them.

    Returns:
        The loggers and the wandb run id (``None`` without wandb), to be kept in checkpoints.
    """
    loggers: list[Logger] = [CSVLogger(exp_name=run_name, log_dir=str(run_dir / "csv"))]
    if cfg.backend == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        offline = cfg.mode == "offline"
        if offline:
            os.environ["WANDB_MODE"] = "offline"
        run_id = wandb_id or uuid.uuid4().hex[:8]
        wb = WandbLogger(
            exp_name=run_name,
            offline=offline,
            save_dir=str(run_dir),
            id=run_id,
            project=cfg.project,
            entity=cfg.entity,
            group=cfg.group,
            mode="offline" if offline else "online",
            config={**config, "run": meta},
        )
        loggers.append(wb)
        wandb_id = run_id
    for logger in loggers:
        if isinstance(logger, CSVLogger):
            logger.log_hparams({**_flatten(config), "run.commit": meta.get("commit", "")})
    return loggers, wandb_id


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def truncate_csv_logs(csv_dir: Path, step: int) -> int:
    """Drop every row after ``step`` from the scalar CSV files under ``csv_dir``.

    Returns:
        The largest step found before truncating (-1 if there was none): the steps that the
        interrupted run had logged, which the other loggers must not receive again.
    """
    from ptsl_torchrl.checkpoint import atomic_write_text

    last = -1
    if not Path(csv_dir).is_dir():
        return last
    for path in sorted(Path(csv_dir).rglob("*.csv")):
        lines = path.read_text().splitlines()
        keep = []
        for line in lines:
            row_step = int(float(line.split(",", 1)[0]))
            last = max(last, row_step)
            if row_step <= step:
                keep.append(line)
        if len(keep) != len(lines):
            atomic_write_text(path, "".join(f"{line}\n" for line in keep))
    return last


class RunLogger:
    """Sends metrics to every logger, each name at most once per step.

    Args:
        loggers: TorchRL loggers; the CSV logger first.
        skip_until: steps up to this one are not sent to the loggers other than CSV (a
            resumed run's steps that they already hold).
    """

    def __init__(self, loggers: Sequence[Logger], *, skip_until: int = -1) -> None:
        self.loggers = list(loggers)
        self.skip_until = skip_until
        self._step = -1
        self._logged: set[str] = set()

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        if step != self._step:
            self._step, self._logged = step, set()
        new = {k: v for k, v in metrics.items() if k not in self._logged}
        self._logged.update(new)
        for logger in self.loggers:
            if step <= self.skip_until and not isinstance(logger, CSVLogger):
                continue
            for name, value in new.items():
                logger.log_scalar(name, value, step=step)

    def finish(self) -> None:
        for logger in self.loggers:
            experiment = getattr(logger, "experiment", None)
            if hasattr(experiment, "finish"):
                experiment.finish()
