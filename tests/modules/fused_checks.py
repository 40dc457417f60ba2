"""Shared by the PTSL and CARE tests of the fused functions."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

import pytest
import torch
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


def python_and_compiled(
    monkeypatch: pytest.MonkeyPatch, module: ModuleType, run: Callable[[], Any]
) -> tuple[Any, Any]:
    """``run()`` on the Python bodies of a fused module (``ptsl_fused``, ``care_fused``), then
    on the compiled ones, which must not call the Python ``_forward`` and ``_backward``."""
    from ptsl_torchrl.modules.native import use_native

    with use_native(False):
        want = run()
    with monkeypatch.context() as m, use_native(True):
        for name in ("_forward", "_backward"):
            m.setattr(module, name, lambda *a, name=name: pytest.fail(f"{name} ran"))
        got = run()
    return got, want


def assert_identical(got: Sequence[Any], want: Sequence[Any]) -> None:
    """The same kernels in the same order: equal bit for bit, not only to tolerance."""
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        if b is None:
            assert a is None
        else:
            torch.testing.assert_close(a, b, rtol=0, atol=0)
