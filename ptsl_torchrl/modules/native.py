"""The fused stacks' bodies compiled as a torch C++ extension, built on first use.

The fused stacks (:mod:`~ptsl_torchrl.modules.ptsl_fused`,
:mod:`~ptsl_torchrl.modules.care_fused`) run a few hundred small tensor operations per step:
views, slices, concatenations and per-task products on top of the large GEMMs. From Python
each pays the interpreter and the binding's argument parsing, and on a CPU that serial time is
a visible share of a step (the other threads wait for it). The same bodies written against
ATen (``csrc/*.cpp``, next to this file) run the same operations in the same order without
that cost. The Python bodies stay: they are the reference (tested equal), and the fallback
where the extension cannot be built.

The extension is built once, with torch's own JIT builder (``torch.utils.cpp_extension.load``:
a C++ compiler and ``ninja``), into a folder of torch's extension cache (``TORCH_EXTENSIONS_DIR``,
by default ``~/.cache/torch_extensions``) named after the torch and Python versions
(:func:`build_directory`); later processes load the cached build. Where the build
fails (no compiler, say), one warning is logged and the Python bodies run.

``PTSL_TORCHRL_NATIVE=0`` in the environment switches the extension off before anything is
built; :func:`use_native` switches it off or on within a block.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import re
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

__all__ = ["available", "build_directory", "built", "extension", "use_native"]

_log = logging.getLogger(__name__)

#: The C++ sources of the extension (and, beside them, the headers they include).
SOURCES = tuple(
    Path(__file__).parent / "csrc" / name
    for name in ("module.cpp", "ptsl_fused.cpp", "care_fused.cpp")
)
#: Its module name (torch versions the build by the sources' hash under this name).
NAME = "ptsl_torchrl_native"
#: The environment variable that switches the extension off (``0``, ``false``, ``off``, ``no``)
#: or on (``1``, ``true``, ``on``, ``yes``, or unset: the default).
ENV_VAR = "PTSL_TORCHRL_NATIVE"
_ENV_VALUES = {"0": False, "false": False, "off": False, "no": False}
_ENV_VALUES |= {"1": True, "true": True, "on": True, "yes": True, "": True}
#: A build lock older than this is a killed build's (a build takes about half a minute).
STALE_LOCK_SECONDS = 15 * 60

_lock = threading.Lock()
_module: ModuleType | None = None
_failed = False


def _enabled_by_environment() -> bool:
    value = os.environ.get(ENV_VAR, "").strip().lower()
    if value not in _ENV_VALUES:
        raise ValueError(
            f"{ENV_VAR} must be one of {sorted(v for v in _ENV_VALUES if v)} or unset, "
            f"got {os.environ[ENV_VAR]!r}"
        )
    return _ENV_VALUES[value]


_enabled = _enabled_by_environment()


def _ninja_on_path() -> None:
    """Put the ``ninja`` of the PyPI package on ``PATH`` if none is there (an unactivated venv)."""
    if shutil.which("ninja") is not None:
        return
    try:
        import ninja  # the PyPI package ships the binary
    except ImportError:
        return
    os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])


def build_directory() -> Path:
    """Where the extension is built and cached: one folder per torch build and Python version.

    torch's builder keys its cache on the sources and flags only; a build made against another
    torch (another virtual env on the same machine) would not load here, so each gets its own.
    """
    import torch

    root = os.environ.get("TORCH_EXTENSIONS_DIR") or Path.home() / ".cache" / "torch_extensions"
    torch_build = re.sub(r"[^A-Za-z0-9.]+", "_", torch.__version__)
    python = f"py{sys.version_info.major}{sys.version_info.minor}"
    return Path(root) / f"{NAME}-torch{torch_build}-{python}"


def _clear_stale_lock(directory: Path) -> None:
    """Remove a build lock left by a killed build, which torch's builder would wait on forever."""
    lock = directory / "lock"
    try:
        age = time.time() - lock.stat().st_mtime
    except FileNotFoundError:
        return
    if age > STALE_LOCK_SECONDS:
        _log.warning("removing %s, left %.0f s ago by a build that did not finish", lock, age)
        lock.unlink(missing_ok=True)


def _build() -> ModuleType | None:
    from torch.utils import cpp_extension

    _ninja_on_path()
    directory = build_directory()
    directory.mkdir(parents=True, exist_ok=True)
    _clear_stale_lock(directory)
    _log.info(
        "loading %s from %s (built there on first use, in about half a minute)", NAME, directory
    )
    # torch rebuilds when the sources or the flags change: the headers' hash is in the flags.
    headers = sorted(SOURCES[0].parent.glob("*.h"))
    digest = hashlib.sha256(b"".join(h.read_bytes() for h in headers)).hexdigest()[:16]
    flags = ["-O3", f"-DPTSL_NATIVE_HEADERS={digest}"]
    # The builder's own diagnostics (compiler checks) are not the caller's warnings: logged.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = cpp_extension.load(
            NAME,
            [str(s) for s in SOURCES],
            extra_cflags=flags,
            build_directory=str(directory),
            verbose=False,
        )
    for w in caught:
        _log.info("while building %s: %s", NAME, w.message)
    return module


def extension() -> ModuleType | None:
    """The compiled extension, built on the first call; None if switched off or unbuildable."""
    global _module, _failed
    if not _enabled:
        return None
    if _module is not None or _failed:
        return _module
    with _lock:
        if _module is None and not _failed:
            try:
                _module = _build()
            except Exception as error:  # no compiler, no ninja, a failed compile
                _failed = True
                _log.warning(
                    "%s could not be built, the fused stacks run their Python bodies: %s",
                    NAME,
                    error,
                )
    return _module


def built() -> ModuleType | None:
    """The extension if it has been built in this process, whether switched on or off now.

    A backward runs the bodies of its forward: a compiled forward's saved tensors are laid
    out for the compiled backward.
    """
    return _module


def available() -> bool:
    """Whether the fused stacks run the compiled bodies now (builds them on the first call)."""
    return extension() is not None


@contextlib.contextmanager
def use_native(enabled: bool) -> Iterator[None]:
    """Within the block, run the compiled bodies (if they build) or the Python ones."""
    global _enabled
    if not isinstance(enabled, bool):
        raise TypeError(f"use_native takes a bool, got {enabled!r}")
    before = _enabled
    _enabled = enabled
    try:
        yield
    finally:
        _enabled = before
