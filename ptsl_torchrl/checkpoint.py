"""Atomic, pickle-free checkpoints, and atomic writes of a run's other files.

A checkpoint is a nested dict of tensors, numbers, strings, lists and dicts, written with
``torch.save`` to a temporary file in the same folder, flushed to disk, moved over the previous
checkpoint with ``os.replace`` (atomic on POSIX), and the folder is flushed too: a crash mid-save
leaves the last good checkpoint untouched, and a crash after it leaves the new one. Loading uses
``torch.load(weights_only=True)``, which refuses to execute arbitrary pickled objects, and
:func:`load_checkpoint` checks that the file is one of ours before anything reads it.
"""

from __future__ import annotations

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "FORMAT",
    "CheckpointError",
    "atomic_write",
    "atomic_write_text",
    "get_rng_state",
    "load_checkpoint",
    "remove_stale_temp_files",
    "save_checkpoint",
    "set_rng_state",
]

#: The ``format`` entry of every checkpoint this library writes.
FORMAT = "ptsl_torchrl.checkpoint/2"
#: The entries every training checkpoint holds.
REQUIRED = ("format", "run", "loss", "optimizers", "replay_buffer", "rng", "counters")
_TMP_MARK = ".tmp-"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}{_TMP_MARK}{os.getpid()}")


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], write: Any) -> Path:
    """Write a file atomically: ``write(f)`` fills a temporary file in the same folder, which
    is flushed to disk and renamed over ``path``; then the folder is flushed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write` of a UTF-8 text."""
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write ``state`` to ``path`` atomically (see :func:`atomic_write`); returns the path."""
    return atomic_write(path, lambda f: torch.save({"format": FORMAT, **state}, f))


def remove_stale_temp_files(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files that a killed save left in ``folder``; returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.iterdir() if p.name.startswith(".") and _TMP_MARK in p.name]
    for p in stale:
        p.unlink()
    return stale


def load_checkpoint(
    path: str | os.PathLike[str], *, required: tuple[str, ...] = REQUIRED
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only``: no code runs).

    Raises:
        CheckpointError: the file is missing, not a torch file, truncated or corrupt, holds
            pickled objects, or is not a checkpoint of this library (``required`` entries).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive
        raise CheckpointError(
            f"{path} cannot be read: the file is truncated, corrupt or not a torch file"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(
            f"{path} holds objects that are not plain tensors, numbers or containers, so it is "
            "not a checkpoint of this library (it was not loaded: loading it could run code)"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path} cannot be read: the file is truncated, corrupt or not a torch file ({first})"
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a checkpoint of this library (not a dict)")
    if state.get("format") != FORMAT:
        found = state.get("format", "no format entry")
        raise CheckpointError(
            f"{path} is not a checkpoint of this library in format {FORMAT!r} (found: {found})"
        )
    missing = [k for k in required if k not in state]
    if missing:
        raise CheckpointError(f"{path} is incomplete: it lacks {missing}")
    return state


def get_rng_state() -> dict[str, Any]:
    """torch (CPU and CUDA), numpy-global and Python ``random`` states, pickle-free."""
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": _python_state_to_plain(random.getstate()),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`get_rng_state` returned."""
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state(
        (
            "MT19937",
            np_state["keys"].numpy().astype(np.uint32),
            np_state["pos"],
            np_state["has_gauss"],
            np_state["cached_gaussian"],
        )
    )
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _python_state_to_plain(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]
