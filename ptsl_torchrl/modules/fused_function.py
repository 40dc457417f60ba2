"""The ``autograd.Function`` plumbing shared by the fused stacks (PTSL's and CARE's).

Each fused stack is a forward that returns its output and the tensors its backward needs, and
a hand-written backward. :class:`FusedFunction` turns such a pair into an autograd function
that also runs under ``torch.vmap`` (SACLoss's twin critics) and ``torch.func.grad``.

Under ``torch.vmap`` a call takes a direct route (``_dispatch``): the tensors are unwrapped
at the vmap level and the function is applied once, one level down, to the stacked tensors.
It is what torch's own handler for an ``autograd.Function`` does, without that handler's
pytree walks over every argument and output, which cost as much as the forward of a small
batch on each critic call. ``fused_applies`` says where the fused stacks cannot run at all.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch
import torch.autograd.forward_ad as forward_ad
from torch import Tensor
from torch.autograd.function import once_differentiable

try:  # functorch's interpreter-stack primitives, which its own autograd.Function vmap uses
    from torch._C._functorch import (
        CVmapInterpreterPtr,
        TransformType,
        _add_batch_dim,
        _unwrap_batched,
        get_interpreter_stack,
        peek_interpreter_stack,
        pop_dynamic_layer_stack,
        push_dynamic_layer_stack,
        unwrap_if_dead,
    )

    _PRIMITIVES = True
except ImportError:  # pragma: no cover - a torch without them
    _PRIMITIVES = False

    def unwrap_if_dead(tensor: Tensor) -> Tensor:
        return tensor


#: Whether ``_dispatch`` takes the direct route under vmap (else torch's own handler).
DIRECT_VMAP = _PRIMITIVES

__all__ = ["FusedCall", "FusedFunction", "fused_applies", "mm"]


def mm(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` for two matrices or two stacks of them (the ensemble axis): ``mm`` or ``bmm``.

    ``torch.matmul`` reaches the same kernels through a broadcast (``expand``, ``reshape``,
    ``view``): a few dispatches more per call, on every product of the fused stacks.
    """
    return torch.mm(a, b) if a.dim() == 2 else torch.bmm(a, b)


def fused_applies() -> bool:
    """Whether a fused function can run under the autograd modes and transforms now active.

    Not under forward-mode AD (``torch.func.jvp``, ``torch.autograd.forward_ad``): the functions
    have no ``jvp``. Not under a gradient transform stacked on a vmap (``vmap(torch.func.grad(f))``,
    per-sample gradients): that transform's backward gets the vmapped (logical) tensors, while
    the intermediates were saved by the batched forward below it, with the ensemble axis. Nor
    under any other functorch transform, nor while ``torch.compile`` traces (it fuses the
    autograd ops' passes itself). Callers take their autograd ops there. Plain calls, vmaps,
    ``torch.func.grad`` and ``grad(vmap(f))`` are fine.
    """
    if torch.compiler.is_compiling():
        return False
    if forward_ad._current_level >= 0:  # a dual level is open
        return False
    if not torch._C._are_functorch_transforms_active():
        return True
    if not _PRIMITIVES:  # the stack cannot be read: only the plain calls
        return False
    seen_vmap = False
    for interpreter in get_interpreter_stack():  # bottom to top
        key = interpreter.key()
        if key == TransformType.Vmap:
            seen_vmap = True
        elif key != TransformType.Grad or seen_vmap:
            return False
    return True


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
        """Apply the function to ``x`` with ``params``; ``static`` is passed on to both halves.

        With grad disabled and no functorch transform active, nothing is recorded and ``run``
        is called directly; under ``torch.vmap`` the rule runs on the unwrapped tensors.
        """
        return _dispatch(FusedCall(cls, static), False, x, params)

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
        # torch's own route under vmap (when _dispatch cannot take the direct one).
        return _batched(info.batch_size, in_dims[2:], call, ensemble, x, params)


def _batched(
    size: int,
    in_dims: tuple[int | None, ...],
    call: FusedCall,
    ensemble: bool,
    x: Tensor,
    params: tuple[Tensor, ...] | list[Tensor],
) -> tuple[Any, Any]:
    """The vmap rule: ``x`` and ``params`` are unwrapped, ``in_dims`` their vmapped axes.

    The vmapped axis becomes (part of) the ensemble axis: the same batched kernels run on the
    stacked weights instead of one call per ensemble member.
    """

    def physical(t: Tensor, dim: int | None) -> Tensor:
        # Stacked parameters (SACLoss's) come with the axis in front: no call for those.
        if dim is None:
            t = t.expand(size, *t.shape)
        elif dim != 0:
            t = t.movedim(dim, 0)
        return t.flatten(0, 1) if ensemble else t

    xs = physical(x, in_dims[0])
    ps = [physical(p, d) for p, d in zip(params, in_dims[1:], strict=True)]
    out = _dispatch(call, True, xs, ps)
    if isinstance(out, tuple):
        if ensemble:
            out = tuple(o.unflatten(0, (size, -1)) for o in out)
        return out, (0,) * len(out)
    if ensemble:
        out = out.unflatten(0, (size, -1))
    return out, 0


def _dispatch(
    call: FusedCall, ensemble: bool, x: Tensor, params: list[Tensor]
) -> Tensor | tuple[Tensor, ...]:
    """``apply``, or under ``torch.vmap`` the vmap rule run directly on the unwrapped tensors.

    torch routes an ``autograd.Function`` under vmap through a generic handler that walks the
    arguments and the outputs with pytree several times: a few hundred microseconds per call
    for a network's forty-odd parameters, as much as the whole forward of a small batch, on
    every critic call of SACLoss. Here the same steps are taken once per tensor: unwrap each
    at the vmap level, run the rule one level down (where ``apply`` records the graph on the
    stacked tensors), wrap the outputs. Any other transform on top (``torch.func.grad``) goes
    through ``apply`` and torch's handlers. With grad disabled and no transform left, nothing
    is recorded and the stack runs without the function.
    """
    function = call.function
    if not torch._C._are_functorch_transforms_active():
        if not torch.is_grad_enabled():
            # No graph to record (acting, SACLoss's target values): the stack runs directly.
            return function.run(x, list(params), *call.static)[0]
        return _apply_plain(function, call, ensemble, x, params)
    if not DIRECT_VMAP:
        return function.apply(call, ensemble, x, *params)
    interpreter = peek_interpreter_stack()
    if interpreter.key() != TransformType.Vmap:
        return function.apply(call, ensemble, x, *params)
    level = interpreter.level()
    x, x_dim = _unwrap_batched(x, level)
    unwrapped = [_unwrap_batched(p, level) for p in params]
    params = [t for t, _ in unwrapped]
    dims = (x_dim, *(d for _, d in unwrapped))
    layer = pop_dynamic_layer_stack()  # one level down, as torch's handler does
    try:
        if all(d is None for d in dims):
            # Nothing batched at this level: the call belongs to the levels below.
            return _dispatch(call, ensemble, x, params)
        size = CVmapInterpreterPtr(interpreter).batchSize()
        out, out_dims = _batched(size, dims, call, ensemble, x, params)
    finally:
        push_dynamic_layer_stack(layer)
    if isinstance(out, tuple):
        return tuple(_add_batch_dim(o, d, level) for o, d in zip(out, out_dims, strict=True))
    return _add_batch_dim(out, out_dims, level)


def _apply_plain(
    function: type[FusedFunction],
    call: FusedCall,
    ensemble: bool,
    x: Tensor,
    params: list[Tensor],
) -> Tensor | tuple[Tensor, ...]:
    """``function.apply`` with no functorch transform active, without its Python prologue.

    With no transform active, ``autograd.Function.apply`` binds the arguments to ``forward``'s
    signature (to fill in defaults for ``setup_context``; ``forward`` has none) and unwraps
    functorch wrappers left over from an exited transform, one Python step per argument (about
    half of a call's cost for a network's forty-odd tensors), then calls the C++ ``apply``.
    Here the same C++ ``apply`` is called directly, after the same unwrapping.
    """
    x = unwrap_if_dead(x)
    params = [unwrap_if_dead(p) for p in params]
    return super(torch.autograd.Function, function).apply(call, ensemble, x, *params)


# ``autograd.Function.apply`` binds its arguments to ``forward``'s signature on every call (to
# fill in defaults for ``setup_context``), and ``inspect.signature`` rebuilds that signature
# each time: tens of microseconds per call, against a few for the binding itself. A stored
# ``__signature__`` is what ``inspect.signature`` returns directly.
FusedFunction.forward.__signature__ = inspect.signature(FusedFunction.forward)
