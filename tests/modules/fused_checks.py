"""Shared by the PTSL and CARE tests of the fused functions."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from torch import nn

#: torch's forward-mode AD loads its jvp decompositions with torch.jit.script (torch 2.13).
FORWARD_AD_WARNING = pytest.mark.filterwarnings(
    "ignore:`torch.jit.script` is deprecated:DeprecationWarning"
)


def fused_and_autograd(module: nn.Module, run: Callable[[], Any]) -> tuple[Any, Any]:
    """``run()`` with ``module.fused`` on, then off: the fused path's result and the autograd's."""
    results = {}
    for fused in (True, False):
        module.fused = fused
        results[fused] = run()
    return results[True], results[False]


def record_applications(monkeypatch: pytest.MonkeyPatch, function: type) -> list[bool]:
    """The ensemble flag of every application of ``function`` (a fused function), in order.

    Both routes that apply it are watched: ``function.apply`` (torch's, under a transform)
    and ``fused_function._apply_plain`` (no transform left).
    """
    from ptsl_torchrl.modules import fused_function

    applied: list[bool] = []
    apply = function.apply
    monkeypatch.setattr(function, "apply", lambda *a: applied.append(a[1]) or apply(*a))
    apply_plain = fused_function._apply_plain
    monkeypatch.setattr(
        fused_function, "_apply_plain", lambda *a: applied.append(a[2]) or apply_plain(*a)
    )
    return applied
