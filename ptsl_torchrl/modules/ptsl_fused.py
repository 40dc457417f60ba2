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
for the ``"grouped"`` layout with a row per task or more (each per-task product one batched
matmul per block of equal counts, :mod:`~ptsl_torchrl.modules.task_blocks`) and no residual;
the backbone uses it there in eager mode and keeps the autograd path everywhere else (residual
modes, batches with a task left out, the other dispatches, and ``torch.compile``, which fuses
those passes itself).

Shapes: a plain call works on the stored shapes (``x`` ``(B, I)``, 2-D matmuls). Under
``torch.vmap`` the ``vmap`` rule moves the vmapped axis of every tensor to the front, as an
ensemble axis ``E``, and runs the same code with batched matmuls over the stacked weights.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ptsl_torchrl.modules import native
from ptsl_torchrl.modules.fused_function import FusedFunction, mm
from ptsl_torchrl.modules.task_blocks import (
    add_per_task,
    per_task_matmul,
    per_task_matmul_backward,
    per_task_sum,
    task_blocks,
)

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


def _split_columns(m: Tensor, at: int, width: int) -> tuple[list[Tensor], Tensor]:
    """``m``'s columns around ``[at, at + width)`` (one or two views) and those columns."""
    rows = [p for p in (m[..., :at], m[..., at + width :]) if p.shape[-1]]
    return rows, m[..., at : at + width]


def _cat_columns(parts: list[Tensor]) -> Tensor:
    """One tensor of ``parts`` side by side (no copy for a single part)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)


def _join_columns(rows: Tensor, cols: Tensor, at: int) -> Tensor:
    """Inverse of :func:`_split_columns` for a gradient: ``cols`` inserted at ``at``."""
    return torch.cat([rows[..., :at], cols, rows[..., at:]], dim=-1)


def _forward(
    x: Tensor, params: list[Tensor], layout: Layout, num_tasks: int, task_at: int | None = None
) -> tuple[Tensor, list[Tensor]]:
    """The stack on the stored shapes, or with a leading ensemble axis: output, saved tensors.

    Saved, per layer: the ``[h ; td ; 1]`` buffer if the layer has an up projection, else its
    input ``h`` (layer 0's is ``x``, not saved); ``P_down h`` if the layer has a down
    projection; the pre-activation if the next layer has a buffer. With task features, then
    layer 0's row weights, row projection and per-task projected features ``u``.

    Task features (``task_at`` not None): the last tensor in ``params`` is a ``(T, d_z)`` table
    whose row ``j`` is, for every row of task ``j``, the input columns ``[at, at + d_z)`` that
    ``x`` leaves out. Layer 0 is linear in them, so they enter as per-task terms computed on
    the ``T`` table rows instead of ``B`` copies in the GEMMs (layer 0 needs a down
    projection):

        SH(x) = x_r W_r^T + c_j,         c_j = z_j W_z^T                 (T, n_out)
        TS_j(P_down x) = (x_r P_r^T) A_j + (b_j + u_j A_j),   u_j = z_j P_z^T   (T, D)

    with ``W_r``/``P_r`` the weight columns of the row inputs ``x_r`` and ``W_z``/``P_z`` those
    of the features.
    """
    *lead, batch, in_dim = x.shape
    blocks = task_blocks(batch, num_tasks)
    last = len(layout) - 1
    saved: list[Tensor] = []
    fold_saved: list[Tensor] = []  # layer 0's, with task features: last in the saved list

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
        fold = i == 0 and task_at is not None
        weight_parts = [weight]
        if fold:
            features = params[-1]  # ([E,] T, d_z)
            width = features.shape[-1]
            n_in = in_dim  # the row inputs only
            weight_parts, weight_z = _split_columns(weight, task_at, width)
            down_parts, down_z = _split_columns(params[slots.down], task_at, width)
            row_down = _cat_columns(down_parts)
            shared_terms = mm(features, weight_z.mT)  # ([E,] T, n_out): c
            projected = mm(features, down_z.mT)  # ([E,] T, D): u
            task_bias = torch.baddbmm(
                task_bias.reshape(-1, 1, d_out),
                projected.reshape(-1, 1, d_in),
                task_weight.reshape(-1, d_in, d_out),
            ).view(*lead, num_tasks, d_out)  # b_j + u_j A_j
            xd = mm(h, row_down.mT)
            saved.append(xd)
        elif slots.down >= 0:
            xd = mm(h, params[slots.down].mT)  # ([E,] B, D)
            saved.append(xd)
        else:
            xd = h
        td = per_task_matmul(xd, task_weight, blocks, bias=task_bias)  # ([E,] B, d_out)
        if buf is not None:
            buf[..., n_in:-1] = td
            buf[..., -1] = 1
            # ([E,] n_out, n_in + D + 1)
            fused_weight = torch.cat([*weight_parts, params[slots.up], bias.unsqueeze(-1)], dim=-1)
            y = mm(buf, fused_weight.mT)
            row_weight = fused_weight[..., :n_in]
        else:
            row_weight = _cat_columns(weight_parts)
            y = mm(h, row_weight.mT)
            y += td
            y += bias.unsqueeze(-2)
        if fold:
            # c_j over task j's block of rows, before the activation.
            add_per_task(y, shared_terms, blocks)
            fold_saved = [row_weight, row_down, projected]
        if i == last:
            return y, saved + fold_saved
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
    task_at: int | None,
    needs_input_grad: bool,
    needs_param_grad: tuple[bool, ...],
) -> tuple[Tensor | None, list[Tensor | None]]:
    """The backward of :func:`_forward`: the input gradient and the parameter ones.

    Only the gradients asked for are computed: SACLoss's actor loss runs the critics with
    detached parameters and needs the gradient of the action only.
    """
    *lead, batch, in_dim = x.shape
    blocks = task_blocks(batch, num_tasks)
    grads: list[Tensor | None] = [None] * len(params)
    if task_at is not None:
        *saved, row_weight_0, row_down_0, projected = saved
        features = params[-1]
        features_index = len(params) - 1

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

    # An expanded gradient (a plain ``.sum()`` of the output has stride 0) would make every
    # batched matmul below copy its per-task blocks one by one: one copy here instead.
    grad = grad_out.contiguous()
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
        fold = i == 0 and task_at is not None
        weight = row_weight_0 if fold else params[slots.weight]
        grad_c = None
        if fold and (need(features_index) or need(slots.weight)):
            # The per-task terms' gradients come from per-task sums over the rows.
            grad_c = per_task_sum(grad_y, blocks)  # ([E,] T, n_out)
        if buf is not None:
            if need(slots.weight, slots.up, slots.bias):
                # ([E,] n_out, n_in + D + 1): W_SH, P_up and (from the ones column) b at once.
                grad_fused = mm(grad_y.mT, buf)
                grad_weight = grad_fused[..., :n_in]
                accumulate(slots.up, grad_fused[..., n_in:-1])
                accumulate(slots.bias, grad_fused[..., -1])
            # Two GEMMs rather than one against the fused weight: grad_h stays contiguous, so
            # the P_down term below accumulates into it in place.
            grad_td = mm(grad_y, params[slots.up])  # ([E,] B, D)
        else:
            if need(slots.bias):
                accumulate(slots.bias, grad_y.sum(-2))
            if need(slots.weight):
                grad_weight = mm(grad_y.mT, h)
            grad_td = grad_y
        if need(slots.weight):
            if fold:
                grad_weight = _join_columns(grad_weight, mm(grad_c.mT, features), task_at)
            accumulate(slots.weight, grad_weight)
        grad_h = mm(grad_y, weight) if need_grad_h else None
        # (lead T, d_in, d_out), (lead T, d_out), ([E,] B, d_in): the task branch's gradients.
        grad_tw, grad_tb, grad_xd = per_task_matmul_backward(
            xd,
            task_weight,
            grad_td,
            blocks,
            weight=need(slots.task_weight),
            bias=need(slots.task_bias) or fold,
            input=need_grad_h or need(slots.down),
        )
        if need(slots.task_weight):
            if fold:
                # The u_j A_j bias term: + u_j^T (sum of task j's gradient rows).
                grad_tw.baddbmm_(projected.reshape(-1, d_in, 1), grad_tb.unsqueeze(-2))
            accumulate(slots.task_weight, grad_tw.view(task_weight.shape))
        if need(slots.task_bias):
            accumulate(slots.task_bias, grad_tb.view(params[slots.task_bias].shape))
        if fold and (need(slots.down) or need(features_index)):
            # u_j enters through b_j + u_j A_j: its gradient is task j's summed rows times A_j^T.
            grad_u = torch.bmm(grad_tb.unsqueeze(-2), task_weight.reshape(-1, d_in, d_out).mT).view(
                *lead, num_tasks, -1
            )
            if need(features_index):
                cols = slice(task_at, task_at + features.shape[-1])
                grads[features_index] = mm(grad_c, params[slots.weight][..., cols]) + mm(
                    grad_u, params[slots.down][..., cols]
                )
        if grad_xd is None:
            break
        if slots.down >= 0:
            down = row_down_0 if fold else params[slots.down]
            if need(slots.down):
                grad_down = mm(grad_xd.mT, h)
                if fold:
                    grad_down = _join_columns(grad_down, mm(grad_u.mT, features), task_at)
                accumulate(slots.down, grad_down)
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


@functools.lru_cache(maxsize=256)
def _flat_layout(layout: Layout) -> tuple[int, ...]:
    """The layout as the compiled bodies take it: six indices per layer, in ``LayerSlots`` order."""
    return tuple(index for slots in layout for index in slots)


def _run(
    x: Tensor, params: list[Tensor], layout: Layout, num_tasks: int, task_at: int | None
) -> tuple[Tensor, list[Tensor]]:
    """:func:`_forward`, compiled where the extension builds (:mod:`.native`)."""
    ext = native.extension()
    if ext is None:
        return _forward(x, params, layout, num_tasks, task_at)
    return ext.ptsl_forward(x, params, _flat_layout(layout), num_tasks, task_at)


def _grad(
    grad_out: Tensor,
    x: Tensor,
    params: list[Tensor],
    saved: list[Tensor],
    layout: Layout,
    *rest: Any,
) -> tuple[Tensor | None, list[Tensor | None]]:
    """:func:`_backward` (``rest``: its arguments after ``layout``), compiled where the extension
    is built."""
    ext = native.extension()
    if ext is None:
        return _backward(grad_out, x, params, saved, layout, *rest)
    return ext.ptsl_backward(grad_out, x, params, saved, _flat_layout(layout), *rest)


class _FusedGroupedPTSL(FusedFunction):
    """The PTSL stack as a :class:`~ptsl_torchrl.modules.fused_function.FusedFunction`."""

    @staticmethod
    def run(
        x: Tensor, params: list[Tensor], layout: Layout, num_tasks: int, task_at: int | None
    ) -> tuple[Tensor, list[Tensor]]:
        return _run(x, params, layout, num_tasks, task_at)

    @staticmethod
    def grad(*args: Any) -> tuple[Tensor | None, list[Tensor | None]]:
        return _grad(*args)


def fused_grouped_ptsl(
    x: Tensor,
    params: list[Tensor],
    layout: Layout,
    num_tasks: int,
    task_features: Tensor | None = None,
    task_at: int = 0,
) -> Tensor:
    """Run a PTSL stack on a task-grouped batch (the ``grouped_task_ids`` layout).

    Args:
        x: ``(B, I)``, rows task-major, ``B >= num_tasks``. With
            ``task_features``, the input's other columns: ``(B, I - d_z)``.
        params: the stack's distinct tensors (a shared projection once).
        layout: per layer, where its tensors are in ``params``.
        num_tasks: ``T``.
        task_features: ``(T, d_z)``, or None: per-task input columns (row ``j`` for every row
            of task ``j``), inserted at column ``task_at`` of the input. Layer 0 must have a
            down projection.
        task_at: where ``task_features`` go among the input columns.

    Returns:
        ``(B, O)``, the backbone's output.
    """
    at = None
    if task_features is not None:
        params = [*params, task_features]
        at = task_at
    # With grad disabled (acting, target values) the stack runs without the function's
    # bookkeeping, which weighs most at acting batch sizes (see FusedFunction.call).
    return _FusedGroupedPTSL.call(x, params, layout, num_tasks, at)
