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
