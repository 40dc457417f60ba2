"""The grouped PTSL stack as one autograd function with a hand-written backward.

:class:`~ptsl_torchrl.modules.ptsl.PTSLBackbone` computes each layer as

    y_i = [h_i ; td_i] [W_SH^i ; P_up^i]^T + b_i,     td_i = TS^i_j(P_down^i h_i),

one matmul over the concatenation of the layer input and the task branch. Written with autograd
ops, that costs memory passes over ``(B, H)`` that a plain MLP does not pay: the concatenation
``[h_i ; td_i]`` in the forward and, in the backward, the sum of the two gradients that reach
``h_i`` (through ``W_SH`` and through ``P_down``); under ``torch.vmap`` (SACLoss's twin critics)
every bias is one more pass, as vmap splits a linear into a batched matmul and an add. Here:

* every layer writes its ReLU output straight into the left part of the next layer's
  ``[h ; td ; 1]`` buffer (``clamp_min(out=...)``) and the task branch fills the next columns,
  so nothing is concatenated;
* the column of ones puts the bias into the GEMM: ``y = [h ; td ; 1] [W_SH ; P_up ; b]^T``, and
  its gradient comes out of the weight-gradient GEMM;
* the backward adds the ``P_down`` gradient into the ``W_SH`` one inside the GEMM
  (``addmm_``/``baddbmm_``, accumulate in place), computes only the gradients asked for (the
  actor loss runs the critics with frozen parameters), and builds no autograd graph.

It computes what the autograd path computes (tested to float tolerance, values and gradients),
for the ``"grouped"`` layout with equal per-task counts and no residual; the backbone uses it
there in eager mode and keeps the autograd path everywhere else (residual modes, uneven counts,
the other dispatches, and ``torch.compile``, which fuses those passes itself).

Shapes: a plain call works on the stored shapes (``x`` ``(B, I)``, 2-D matmuls). Under
``torch.vmap`` the ``vmap`` rule moves the vmapped axis of every tensor to the front, as an
ensemble axis ``E``, and runs the same code with batched matmuls over the stacked weights.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

from ptsl_torchrl.modules.fused_function import FusedFunction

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
    """The stack on the stored shapes, or with a leading ensemble axis: output, saved tensors.

    Saved, per layer: the ``[h ; td ; 1]`` buffer if the layer has an up projection, else its
    input ``h`` (layer 0's is ``x``, not saved); ``P_down h`` if the layer has a down
    projection; the pre-activation if the next layer has a buffer.
    """
    *lead, batch, in_dim = x.shape
    per_task = batch // num_tasks
    last = len(layout) - 1
    saved: list[Tensor] = []

    def buffer_for(slots: LayerSlots, width: int) -> Tensor | None:
        """The ``[h ; td ; 1]`` buffer of a layer with an up projection, else ``None``.

        The column of ones puts the bias inside the GEMM: no broadcast pass over ``(B, H)``.
        It is written next to ``td`` (below), when those cache lines are already loaded.
        """
        if slots.up < 0:
            return None
        return x.new_empty(*lead, batch, width + params[slots.up].shape[-1] + 1)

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
            xd = torch.matmul(h, params[slots.down].mT)  # ([E,] B, D)
            saved.append(xd)
        else:
            xd = h
        td = torch.baddbmm(
            task_bias.reshape(-1, 1, d_out),
            xd.reshape(-1, per_task, d_in),
            task_weight.reshape(-1, d_in, d_out),
        ).view(*lead, batch, d_out)
        if buf is not None:
            buf[..., n_in:-1] = td
            buf[..., -1] = 1
            # ([E,] n_out, n_in + D + 1)
            fused_weight = torch.cat([weight, params[slots.up], bias.unsqueeze(-1)], dim=-1)
            y = torch.matmul(buf, fused_weight.mT)
        else:
            y = torch.matmul(h, weight.mT)
            y += td
            y += bias.unsqueeze(-2)
        if i == last:
            return y, saved
        # ReLU straight into the next layer's buffer: no separate concatenation pass.
        buf = buffer_for(layout[i + 1], n_out)
        if buf is None:
            h = y.clamp_min_(0)
        else:
            h = torch.clamp_min(y, 0, out=buf[..., :n_out])
            # The ReLU mask of the backward is read from the contiguous pre-activation: from
            # the strided view in the buffer it runs at about half the speed.
            saved.append(y)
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
    """The backward of :func:`_forward`: the input gradient and the parameter ones.

    Only the gradients asked for are computed: SACLoss's actor loss runs the critics with
    detached parameters and needs the gradient of the action only.
    """
    *lead, batch, in_dim = x.shape
    per_task = batch // num_tasks
    grads: list[Tensor | None] = [None] * len(params)

    def need(*indices: int) -> bool:
        return any(k >= 0 and needs_param_grad[k] for k in indices)

    def accumulate(index: int, grad: Tensor) -> None:
        # Shared projections appear in several layers: their gradients add up, in place (every
        # tensor stored here was made by this function, none aliases another slot).
        if grads[index] is None:
            grads[index] = grad
        else:
            grads[index].add_(grad)

    # Unpack the saved list into per-layer entries, in forward order.
    layers: list[tuple[Tensor | None, Tensor, Tensor | None]] = []
    pre_activations: list[Tensor | None] = []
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
        layers.append((buf, h, xd))
        pre = None
        if i < len(layout) - 1 and layout[i + 1].up >= 0:
            pre = saved[pos]
            pos += 1
        pre_activations.append(pre)

    grad = grad_out
    for i in range(len(layout) - 1, -1, -1):
        slots = layout[i]
        buf, h, xd = layers[i]
        if xd is None:
            xd = h
        n_in = h.shape[-1]
        task_weight = params[slots.task_weight]
        d_in, d_out = task_weight.shape[-2:]
        if i < len(layout) - 1:
            # d ReLU, masked by the pre-activation or by the output (the next layer's h).
            pre = pre_activations[i]
            mask = layers[i + 1][1] if pre is None else pre
            # In place: ``grad`` is this function's own ``grad_h`` of the layer above.
            grad_y = torch.ops.aten.threshold_backward.grad_input(grad, mask, 0, grad_input=grad)
        else:
            grad_y = grad
        need_grad_h = i > 0 or needs_input_grad
        weight = params[slots.weight]
        if buf is not None:
            if need(slots.weight, slots.up, slots.bias):
                # ([E,] n_out, n_in + D + 1): W_SH, P_up and (from the ones column) b at once.
                grad_fused = torch.matmul(grad_y.mT, buf)
                accumulate(slots.weight, grad_fused[..., :n_in])
                accumulate(slots.up, grad_fused[..., n_in:-1])
                accumulate(slots.bias, grad_fused[..., -1])
            # Two GEMMs rather than one against the fused weight: grad_h stays contiguous, so
            # the P_down term below accumulates into it in place.
            grad_td = torch.matmul(grad_y, params[slots.up])  # ([E,] B, D)
            grad_h = torch.matmul(grad_y, weight) if need_grad_h else None
        else:
            if need(slots.bias):
                accumulate(slots.bias, grad_y.sum(-2))
            if need(slots.weight):
                accumulate(slots.weight, torch.matmul(grad_y.mT, h))
            grad_h = torch.matmul(grad_y, weight) if need_grad_h else None
            grad_td = grad_y
        grad_td = grad_td.reshape(-1, per_task, d_out)
        xd_grouped = xd.reshape(-1, per_task, d_in)
        if need(slots.task_weight):
            grad_tw = torch.bmm(xd_grouped.mT, grad_td)
            accumulate(slots.task_weight, grad_tw.view(task_weight.shape))
        if need(slots.task_bias):
            grad_tb = grad_td.sum(-2)
            accumulate(slots.task_bias, grad_tb.view(params[slots.task_bias].shape))
        if not need_grad_h and not need(slots.down):
            break
        grad_xd = torch.bmm(grad_td, task_weight.reshape(-1, d_in, d_out).mT).view(
            *lead, batch, d_in
        )
        if slots.down >= 0:
            down = params[slots.down]
            if need(slots.down):
                accumulate(slots.down, torch.matmul(grad_xd.mT, h))
            if need_grad_h:
                # The P_down gradient is added inside the GEMM (beta = 1), not in a pass of its
                # own.
                if lead:
                    grad_h.baddbmm_(grad_xd, down)
                else:
                    grad_h.addmm_(grad_xd, down)
        elif need_grad_h:
            grad_h += grad_xd
        if not need_grad_h:
            break
        grad = grad_h
    return (grad if needs_input_grad else None), grads


class _FusedGroupedPTSL(FusedFunction):
    """The PTSL stack as a :class:`~ptsl_torchrl.modules.fused_function.FusedFunction`."""

    @staticmethod
    def run(
        x: Tensor, params: list[Tensor], layout: Layout, num_tasks: int
    ) -> tuple[Tensor, list[Tensor]]:
        return _forward(x, params, layout, num_tasks)

    @staticmethod
    def grad(*args: Any) -> tuple[Tensor | None, list[Tensor | None]]:
        return _backward(*args)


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
    if not torch.is_grad_enabled() and not torch._C._are_functorch_transforms_active():
        # No graph to record (acting, target values): the stack runs directly, without the
        # autograd.Function's bookkeeping, which weighs most at acting batch sizes.
        # Under vmap the function's rule is still needed to batch the ensemble in one call.
        return _forward(x, params, layout, num_tasks)[0]
    return _FusedGroupedPTSL.call(x, params, layout, num_tasks)
