"""Graceful stop of a training run on SIGINT, SIGTERM or SIGUSR2.

SIGUSR2 is what SLURM (``--signal``) and submitit send before a preemption or a time limit;
SIGTERM is what schedulers send to stop a job; SIGINT is Ctrl-C. On the first of them the
training loop is asked to stop at its next checkpoint-safe point (the end of the current
episode), write a checkpoint and return. A second signal restores the default handlers and
re-raises itself, so that a second Ctrl-C stops at once (the previous checkpoint stays intact).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from types import FrameType, TracebackType

__all__ = ["STOP_SIGNALS", "GracefulStop"]

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)


class GracefulStop:
    """Context manager that records the first stop signal instead of dying on it.

    Attributes:
        signal: the signal received (``None`` while none was).

    Examples:
        >>> with GracefulStop() as stop:
        ...     while not stop.signal:
        ...         pass  # work; check ``stop.signal`` at safe points
    """

    def __init__(self, message: str = "") -> None:
        self.message = message
        self.signal: signal.Signals | None = None
        self._previous: dict[signal.Signals, object] = {}

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._restore()

    def _restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        sig = signal.Signals(signum)
        if self.signal is not None:
            sys.stderr.write(f"\n{sig.name} again: stopping now, without a checkpoint\n")
            self._restore()
            os.kill(os.getpid(), signum)
            return
        self.signal = sig
        sys.stderr.write(f"\n{sig.name} received: {self.message}\n")
        sys.stderr.flush()

    @property
    def exit_code(self) -> int:
        """The shell's exit code for death by the received signal (128 + its number)."""
        return 128 + int(self.signal) if self.signal is not None else 0
