"""The fused stacks' bodies compiled as a torch C++ extension, built on first use.

The fused PTSL stack (:mod:`~ptsl_torchrl.modules.ptsl_fused`) runs a few hundred small tensor
operations per step: views, slices, concatenations and per-task products on top of the large
GEMMs. From Python each pays the interpreter and the binding's argument parsing, and on a CPU
that serial time is a visible share of a step (the other threads wait for it). The same bodies
written against ATen (``csrc/*.cpp``, next to this file) run the same operations in the same
order without that cost. The Python bodies stay: they are the reference (tested equal), and the
fallback where the extension cannot be built.

The extension is built once, with torch's own JIT builder (``torch.utils.cpp_extension.load``:
a C++ compiler and ``ninja``), into torch's extension cache (``TORCH_EXTENSIONS_DIR``, by
default ``~/.cache/torch_extensions``); later processes load the cached build. Where the build
fails (no compiler, say), one warning is logged and the Python bodies run.

``PTSL_TORCHRL_NATIVE=0`` in the environment switches the extension off before anything is
built; :func:`use_native` switches it off or on within a block.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

__all__ = ["available", "built", "extension", "use_native"]

_log = logging.getLogger(__name__)

#: The C++ sources of the extension (and, beside them, the headers they include).
SOURCES = tuple(
    Path(__file__).parent / "csrc" / name
    for name in ("module.cpp", "ptsl_fused.cpp", "care_fused.cpp")
)
#: Its module name (torch versions the build by the sources' hash under this name).
NAME = "ptsl_torchrl_native"
#: The environment variable that switches the extension off (``0``, ``false``, ``off``, ``no``).
ENV_VAR = "PTSL_TORCHRL_NATIVE"

_lock = threading.Lock()
_module: ModuleType | None = None
_failed = False
_enabled = os.environ.get(ENV_VAR, "1").strip().lower() not in {"0", "false", "off", "no"}


def _ninja_on_path() -> None:
    """Put the ``ninja`` of the PyPI package on ``PATH`` if none is there (an unactivated venv)."""
    if shutil.which("ninja") is not None:
        return
    try:
        import ninja  # the PyPI package ships the binary
    except ImportError:
        return
    os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])


def _build() -> ModuleType | None:
    from torch.utils import cpp_extension

    _ninja_on_path()
    _log.info("building %s (once; cached under torch's extension directory)", NAME)
    # torch rebuilds when the sources or the flags change: the headers' hash is in the flags.
    headers = sorted(SOURCES[0].parent.glob("*.h"))
    digest = hashlib.sha256(b"".join(h.read_bytes() for h in headers)).hexdigest()[:16]
    flags = ["-O3", f"-DPTSL_NATIVE_HEADERS={digest}"]
    # The builder's own diagnostics (compiler checks) are not the caller's warnings: logged.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = cpp_extension.load(
            NAME, [str(s) for s in SOURCES], extra_cflags=flags, verbose=False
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
