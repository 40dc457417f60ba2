"""The ``autograd.Function`` plumbing shared by the fused stacks (PTSL's and CARE's).

Each fused stack is a forward that returns its output and the tensors its backward needs, and
a hand-written backward. :class:`FusedFunction` turns such a pair into an autograd function
that also runs under ``torch.vmap`` (SACLoss's twin critics) and ``torch.func.grad``.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["FusedCall", "FusedFunction"]


class FusedCall:
    """One call: its function, its static arguments, and the slot for the intermediates.

    ``torch.vmap`` and ``autograd.Function`` walk every argument with pytree at each call: a
    layout passed as nested named tuples is a few hundred leaves to visit, this object is one.
    ``setup_context`` sees only inputs and outputs, so the forward leaves the tensors the
    backward needs in ``saved`` (returning them as extra outputs would make vmap wrap and
    unwrap each of them).
    """

    __slots__ = ("function", "saved", "static")

    def __init__(self, function: type[FusedFunction], static: tuple[Any, ...]) -> None:
        self.function = function
        self.static = static
        self.saved: Any = None


class FusedFunction(torch.autograd.Function):
    """``(call, ensemble, x, *params) -> out`` around a hand-written forward and backward.

    A subclass defines two static methods, looked up at each call:

    * ``run(x, params, *static) -> (out, saved)``, ``out`` a tensor or a tuple of tensors;
    * ``grad(grad_out, x, params, saved, *static, needs_x, needs_params) -> (grad_x, grads)``,
      computing only the gradients asked for (``grads``: one entry per parameter, or None);
      ``grad_out`` is the output's gradient, or for a tuple output the tuple of theirs (an
      unused output's is None),

    and is called through :meth:`call`. ``ensemble=False``: the stored shapes; ``True``: every
    tensor has a leading ensemble axis (only the ``vmap`` rule passes ``True``; nested vmaps
    fold into one axis). ``setup_context`` moves the forward's intermediates onto ``ctx``: they
    are neither inputs nor outputs, so they are kept as attributes, not through
    ``save_for_backward``, and live as long as the graph (a ``retain_graph`` backward can run
    again).
    """

    @staticmethod
    def run(x: Tensor, params: list[Tensor], *static: Any) -> tuple[Tensor, Any]:
        raise NotImplementedError

    @staticmethod
    def grad(
        grad_out: Tensor, x: Tensor, params: list[Tensor], saved: Any, *static: Any
    ) -> tuple[Tensor | None, list[Tensor | None]]:
        raise NotImplementedError

    @classmethod
    def call(cls, x: Tensor, params: list[Tensor], *static: Any) -> Tensor | tuple[Tensor, ...]:
        """Apply the function to ``x`` with ``params``; ``static`` is passed on to both halves."""
        return cls.apply(FusedCall(cls, static), False, x, *params)

    @staticmethod
    def forward(
        call: FusedCall, ensemble: bool, x: Tensor, *params: Tensor
    ) -> Tensor | tuple[Tensor, ...]:
        out, call.saved = call.function.run(x, list(params), *call.static)
        return out

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        call, _, x, *params = inputs
        ctx.call = call
        ctx.save_for_backward(x, *params)
        # Not emptied: under torch.func.grad this runs twice per call (inner and grad level).
        ctx.intermediates = call.saved
        ctx.set_materialize_grads(False)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, *grad_outs: Tensor | None) -> tuple[Tensor | None, ...]:
        x, *params = ctx.saved_tensors
        if all(g is None for g in grad_outs):
            return (None,) * (3 + len(params))
        grad_out = grad_outs[0] if len(grad_outs) == 1 else grad_outs
        call = ctx.call
        grad_x, grads = call.function.grad(
            grad_out,
            x,
            params,
            ctx.intermediates,
            *call.static,
            ctx.needs_input_grad[2],
            ctx.needs_input_grad[3:],
        )
        return (None, None, grad_x, *grads)

    @staticmethod
    def vmap(
        info: Any,
        in_dims: tuple[int | None, ...],
        call: FusedCall,
        ensemble: bool,
        x: Tensor,
        *params: Tensor,
    ) -> tuple[Any, Any]:
        # The vmapped axis becomes (part of) the ensemble axis: the same batched kernels run
        # on the stacked weights instead of one call per ensemble member.
        size = info.batch_size

        def physical(t: Tensor, dim: int | None) -> Tensor:
            # Stacked parameters (SACLoss's) come with the axis in front: no call for those.
            if dim is None:
                t = t.expand(size, *t.shape)
            elif dim != 0:
                t = t.movedim(dim, 0)
            return t.flatten(0, 1) if ensemble else t

        xs = physical(x, in_dims[2])
        ps = [physical(p, d) for p, d in zip(params, in_dims[3:], strict=True)]
        out = call.function.apply(call, True, xs, *ps)
        if isinstance(out, tuple):
            if ensemble:
                out = tuple(o.unflatten(0, (size, -1)) for o in out)
            return out, (0,) * len(out)
        if ensemble:
            out = out.unflatten(0, (size, -1))
        return out, 0


# ``autograd.Function.apply`` binds its arguments to ``forward``'s signature on every call (to
# fill in defaults for ``setup_context``), and ``inspect.signature`` rebuilds that signature
# each time: tens of microseconds per call, against a few for the binding itself. A stored
# ``__signature__`` is what ``inspect.signature`` returns directly.
FusedFunction.forward.__signature__ = inspect.signature(FusedFunction.forward)
