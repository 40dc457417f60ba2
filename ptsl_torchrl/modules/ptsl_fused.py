"""The grouped PTSL stack as one autograd function with a hand-written backward.

:class:`~ptsl_torchrl.modules.ptsl.PTSLBackbone` computes each layer as

    y_i = [h_i ; td_i] [W_SH^i ; P_up^i]^T + b_i,     td_i = TS^i_j(P_down^i h_i),

one matmul over the concatenation of the layer input and the task branch. Written with autograd
ops, that costs two memory passes per layer that a plain MLP does not pay: the concatenation
``[h_i ; td_i]`` in the forward, and in the backward the sum of the two gradients that reach
``h_i`` (through ``W_SH`` and through ``P_down``). This function removes both:

* every layer writes its ReLU output straight into the left part of the next layer's
  ``[h ; td]`` buffer (``clamp_min(out=...)``), and the task branch fills the right part, so
  nothing is concatenated;
* the backward adds the ``P_down`` gradient into the ``W_SH`` one inside the GEMM
  (``baddbmm_``, accumulate-in-place) instead of in a separate pass, and runs each layer with a
  fixed handful of batched matmuls and no autograd graph.

It computes exactly what the autograd path computes (tested to float tolerance, values and
gradients), only for the ``"grouped"`` layout with equal per-task counts and no residual; the
backbone uses it there in eager mode and keeps the autograd path everywhere else (residual
modes, uneven counts, the other dispatches, ``torch.compile``, whose fusion makes it moot).

Every tensor carries a leading ensemble axis ``E`` inside this file: ``E = 1`` for a plain call,
``E = 2`` for SACLoss's twin critics, whose stacked parameters arrive through ``torch.vmap`` (the
``vmap`` rule below moves the vmapped axis to the front and runs the same kernels batched).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["LayerSlots", "fused_grouped_ptsl"]


class LayerSlots(NamedTuple):
    """Indices of one PTSL layer's tensors in the flat parameter tuple (``-1``: absent)."""

    weight: int  # W_SH, (n_out, n_in)
    bias: int  # b, (n_out,)
    down: int  # P_down, (D, n_in), or -1 (the task branch reads h directly)
    up: int  # P_up, (n_out, D), or -1 (the task branch outputs n_out features)
    task_weight: int  # TS weights, (T, d_in, d_out)
    task_bias: int  # TS biases, (T, d_out)


Layout = tuple[LayerSlots, ...]


def _forward(
    x: Tensor, params: list[Tensor], layout: Layout, num_tasks: int
) -> tuple[Tensor, list[Tensor]]:
    """Ensemble-form forward. Returns the output and the tensors the backward reads.

    Saved, per layer: the ``[h ; td ; 1]`` buffer if the layer has an up projection, else its
    input ``h`` (layer 0's is ``x``, not saved); ``P_down h`` if the layer has a down
    projection; the concatenated weight ``[W_SH ; P_up ; b]`` if it has an up projection.
    """
    ens, batch, in_dim = x.shape
    per_task = batch // num_tasks
    last = len(layout) - 1
    saved: list[Tensor] = []

    def buffer_for(slots: LayerSlots, width: int) -> Tensor | None:
        """The ``[h ; td ; 1]`` buffer of a layer with an up projection, else ``None``.

        The column of ones puts the bias inside the GEMM: no broadcast pass over ``(B, H)``.
        """
        if slots.up < 0:
            return None
        buf = x.new_empty(ens, batch, width + params[slots.up].shape[-1] + 1)
        buf[..., -1] = 1
        return buf

    buf = buffer_for(layout[0], in_dim)
    if buf is not None:
        buf[..., :in_dim] = x
        h = buf[..., :in_dim]
    else:
        h = x
    for i, slots in enumerate(layout):
        weight, bias = params[slots.weight], params[slots.bias]
        n_out, n_in = weight.shape[-2:]
        task_weight, task_bias = params[slots.task_weight], params[slots.task_bias]
        d_in, d_out = task_weight.shape[-2:]
        if buf is not None:
            saved.append(buf)
        elif i > 0:
            saved.append(h)
        if slots.down >= 0:
            xd = torch.bmm(h, params[slots.down].transpose(-1, -2))  # (E, B, D)
            saved.append(xd)
        else:
            xd = h
        td = torch.baddbmm(
            task_bias.reshape(ens * num_tasks, 1, d_out),
            xd.reshape(ens * num_tasks, per_task, d_in),
            task_weight.reshape(ens * num_tasks, d_in, d_out),
        ).view(ens, batch, d_out)
        if buf is not None:
            buf[..., n_in:-1] = td
            # (E, n_out, n_in + D + 1)
            fused_weight = torch.cat([weight, params[slots.up], bias.unsqueeze(-1)], dim=-1)
            saved.append(fused_weight)
            y = torch.bmm(buf, fused_weight.transpose(-1, -2))
        else:
            y = torch.baddbmm(bias.unsqueeze(-2), h, weight.transpose(-1, -2))
            y += td
        if i == last:
            return y, saved
        # ReLU straight into the next layer's buffer: no separate concatenation pass.
        buf = buffer_for(layout[i + 1], n_out)
        h = y.clamp_min_(0) if buf is None else torch.clamp_min(y, 0, out=buf[..., :n_out])
    raise AssertionError("unreachable: a PTSL stack has at least one layer")


def _backward(
    grad_out: Tensor,
    x: Tensor,
    params: list[Tensor],
    saved: list[Tensor],
    layout: Layout,
    num_tasks: int,
    needs_input_grad: bool,
    needs_param_grad: tuple[bool, ...],
) -> tuple[Tensor | None, list[Tensor | None]]:
    """Ensemble-form backward of :func:`_forward`: the input gradient and the parameter ones.

    Only the gradients asked for are computed: SACLoss's actor loss runs the critics with
    detached parameters and needs the gradient of the action only.
    """
    ens, batch, in_dim = x.shape
    per_task = batch // num_tasks
    grads: list[Tensor | None] = [None] * len(params)

    def need(*indices: int) -> bool:
        return any(k >= 0 and needs_param_grad[k] for k in indices)

    def accumulate(index: int, grad: Tensor) -> None:
        # Shared projections appear in several layers: their gradients add up.
        grads[index] = grad if grads[index] is None else grads[index] + grad

    # Unpack the saved list into per-layer entries, in forward order.
    layers: list[tuple[Tensor | None, Tensor, Tensor | None, Tensor | None]] = []
    pos = 0
    for i, slots in enumerate(layout):
        n_in = in_dim if i == 0 else params[layout[i - 1].weight].shape[-2]
        buf = None
        if slots.up >= 0:
            buf = saved[pos]
            pos += 1
            h = buf[..., :n_in]
        elif i > 0:
            h = saved[pos]
            pos += 1
        else:
            h = x
        xd = None
        if slots.down >= 0:
            xd = saved[pos]
            pos += 1
        fused_weight = None
        if slots.up >= 0:
            fused_weight = saved[pos]
            pos += 1
        layers.append((buf, h, xd, fused_weight))

    grad = grad_out
    for i in range(len(layout) - 1, -1, -1):
        slots = layout[i]
        buf, h, xd, fused_weight = layers[i]
        if xd is None:
            xd = h
        n_in = h.shape[-1]
        task_weight = params[slots.task_weight]
        d_in, d_out = task_weight.shape[-2:]
        if i < len(layout) - 1:
            # d ReLU: the layer's output is the next layer's input h (saved there).
            grad_y = torch.ops.aten.threshold_backward(grad, layers[i + 1][1], 0)
        else:
            grad_y = grad
        need_grad_h = i > 0 or needs_input_grad
        weight = params[slots.weight]
        if fused_weight is not None:
            if need(slots.weight, slots.up, slots.bias):
                # (E, n_out, n_in + D + 1): W_SH, P_up and (from the ones column) b at once.
                grad_fused = torch.bmm(grad_y.transpose(-1, -2), buf)
                accumulate(slots.weight, grad_fused[..., :n_in])
                accumulate(slots.up, grad_fused[..., n_in:-1])
                accumulate(slots.bias, grad_fused[..., -1])
            # Two GEMMs rather than one against the fused weight: grad_h stays contiguous, so
            # the P_down term below accumulates into it in place.
            grad_td = torch.bmm(grad_y, params[slots.up])  # (E, B, D)
            grad_h = torch.bmm(grad_y, weight) if need_grad_h else None
        else:
            if need(slots.bias):
                accumulate(slots.bias, grad_y.sum(-2))
            if need(slots.weight):
                accumulate(slots.weight, torch.bmm(grad_y.transpose(-1, -2), h))
            grad_h = torch.bmm(grad_y, weight) if need_grad_h else None
            grad_td = grad_y
        grad_td = grad_td.reshape(ens * num_tasks, per_task, d_out)
        xd_grouped = xd.reshape(ens * num_tasks, per_task, d_in)
        if need(slots.task_weight):
            grad_tw = torch.bmm(xd_grouped.transpose(-1, -2), grad_td)
            accumulate(slots.task_weight, grad_tw.view(ens, num_tasks, d_in, d_out))
        if need(slots.task_bias):
            accumulate(slots.task_bias, grad_td.sum(-2).view(ens, num_tasks, d_out))
        if not need_grad_h and not need(slots.down):
            break
        grad_xd = torch.bmm(
            grad_td, task_weight.reshape(ens * num_tasks, d_in, d_out).transpose(-1, -2)
        ).view(ens, batch, d_in)
        if slots.down >= 0:
            down = params[slots.down]
            if need(slots.down):
                accumulate(slots.down, torch.bmm(grad_xd.transpose(-1, -2), h))
            if need_grad_h:
                # The P_down gradient is added inside the GEMM (beta = 1), not in a pass of its
                # own.
                grad_h.baddbmm_(grad_xd, down)
        elif need_grad_h:
            grad_h += grad_xd
        if not need_grad_h:
            break
        grad = grad_h
    return (grad if needs_input_grad else None), grads


class _FusedGroupedPTSL(torch.autograd.Function):
    """``(ensemble, layout, num_tasks, x, *params) -> (out, *saved)``.

    ``ensemble=False``: logical shapes (``x`` ``(B, I)``, parameters as stored); ``True``:
    every tensor has a leading ensemble axis. The extra outputs are the tensors saved for the
    backward (returned so that ``setup_context`` can keep them); they are non-differentiable.
    """

    @staticmethod
    def forward(
        ensemble: bool, layout: Layout, num_tasks: int, x: Tensor, *params: Tensor
    ) -> tuple[Tensor, ...]:
        if not ensemble:
            x = x.unsqueeze(0)
            params = tuple(p.unsqueeze(0) for p in params)
        out, saved = _forward(x, list(params), layout, num_tasks)
        return (out if ensemble else out.squeeze(0), *saved)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: tuple[Tensor, ...]) -> None:
        ensemble, layout, num_tasks, x, *params = inputs
        ctx.ensemble, ctx.layout, ctx.num_tasks = ensemble, layout, num_tasks
        ctx.save_for_backward(x, *params, *output[1:])
        ctx.num_params = len(params)
        ctx.mark_non_differentiable(*output[1:])
        ctx.set_materialize_grads(False)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: Tensor | None, *_: Tensor | None) -> tuple[Tensor | None, ...]:
        x, *rest = ctx.saved_tensors
        params, saved = rest[: ctx.num_params], rest[ctx.num_params :]
        none = (None,) * (4 + ctx.num_params)
        if grad_out is None:
            return none
        if not ctx.ensemble:
            x = x.unsqueeze(0)
            params = [p.unsqueeze(0) for p in params]
            grad_out = grad_out.unsqueeze(0)
        grad_x, grads = _backward(
            grad_out,
            x,
            list(params),
            list(saved),
            ctx.layout,
            ctx.num_tasks,
            ctx.needs_input_grad[3],
            ctx.needs_input_grad[4:],
        )
        if not ctx.ensemble:
            grad_x = None if grad_x is None else grad_x.squeeze(0)
            grads = [None if g is None else g.squeeze(0) for g in grads]
        return (None, None, None, grad_x, *grads)

    @staticmethod
    def vmap(
        info: Any,
        in_dims: tuple[int | None, ...],
        ensemble: bool,
        layout: Layout,
        num_tasks: int,
        x: Tensor,
        *params: Tensor,
    ) -> tuple[tuple[Tensor, ...], tuple[int, ...]]:
        # The vmapped axis becomes (part of) the ensemble axis: the same batched kernels run
        # on the stacked weights instead of one call per ensemble member.
        size = info.batch_size

        def physical(t: Tensor, dim: int | None) -> Tensor:
            t = t.expand(size, *t.shape) if dim is None else t.movedim(dim, 0)
            return t.flatten(0, 1) if ensemble else t

        xs = physical(x, in_dims[3])
        ps = [physical(p, d) for p, d in zip(params, in_dims[4:], strict=True)]
        outs = _FusedGroupedPTSL.apply(True, layout, num_tasks, xs, *ps)
        if ensemble:
            outs = tuple(o.unflatten(0, (size, -1)) for o in outs)
        return tuple(outs), (0,) * len(outs)


def fused_grouped_ptsl(x: Tensor, params: list[Tensor], layout: Layout, num_tasks: int) -> Tensor:
    """Run a PTSL stack on a task-grouped batch with equal per-task counts.

    Args:
        x: ``(B, I)``; ``B`` must be a multiple of ``num_tasks``, rows task-major.
        params: the stack's distinct tensors (a shared projection once).
        layout: per layer, where its tensors are in ``params``.
        num_tasks: ``T``.

    Returns:
        ``(B, O)``, the backbone's output.
    """
    return _FusedGroupedPTSL.apply(False, layout, num_tasks, x, *params)[0]
