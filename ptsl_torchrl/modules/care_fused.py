"""CARE's encoder on a task-grouped batch as one autograd function with a hand-written backward.

:class:`~ptsl_torchrl.modules.care.CAREEncoder` computes, for the ``P`` rows of each task ``t``
(task-major, counts as equal as possible: see :mod:`~ptsl_torchrl.modules.task_blocks`),

    z_t = MLP_z(ReLU(l_t)),   w_t = softmax(MLP_w(z_t)),
    e = Σ_k w_tk ReLU(s W^in_k + b^in_k) W^out_k + Σ_k w_tk b^out_k
      = ReLU(s [w_t1 W^in_1, ..., w_tK W^in_K] + [w_t1 b^in_1, ...]) [W^out_1; ...; W^out_K] + ...

(softmax weights are positive, so they move inside the ReLU), and outputs ``[e ; z_t]``.

Written with autograd ops that is about forty small operations per call, a third of them on
the ``T`` table rows, each recording a graph node, and under ``torch.vmap`` (SACLoss's twin
critics) each also going through a batching rule. Here the forward runs the same kernels with
no graph, the ReLUs in place and the output written in place of a concatenation; the backward
computes only the gradients asked for (the actor loss runs the critics with detached
parameters, so their encoder records nothing at all). Values and gradients match the autograd
path to float tolerance, for every detach option (tested).

Shapes: a plain call works on the stored shapes. Under ``torch.vmap`` the rule moves the vmapped
axis of every tensor to the front, as an ensemble axis, and runs the same code with batched
matmuls over the stacked weights (``*lead`` below is ``()`` or ``(E,)``).
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ptsl_torchrl.modules import native
from ptsl_torchrl.modules.fused_function import FusedFunction, mm
from ptsl_torchrl.modules.task_blocks import (
    add_per_task,
    copy_per_task_,
    per_task_matmul,
    per_task_matmul_backward,
    per_task_sum,
    task_blocks,
)

__all__ = ["CARELayout", "fused_grouped_care"]

#: One linear layer of a task-row MLP: indices of its weight ``(out, in)`` and bias in the flat
#: parameter tuple, and whether a ReLU follows it.
Linear = tuple[int, int, bool]


class CARELayout(NamedTuple):
    """Where the encoder's tensors are in the flat tuple, and what it detaches."""

    embeddings: int  # (T, E), frozen
    input_relu: bool  # ReLU on the embeddings before the first linear
    task_chain: tuple[Linear, ...]  # ReLU(l) -> z
    attention_chain: tuple[Linear, ...]  # z -> attention logits
    expert_in: tuple[int, int]  # (K, obs, h), (K, h)
    expert_out: tuple[int, int]  # (K, h, f), (K, f)
    num_tasks: int
    detach_task_encoding: bool
    detach_task_encoding_in_attention: bool
    detach_state_encoding: bool
    task_params: tuple[int, ...]  # the task chain's tensors
    attention_params: tuple[int, ...]  # the attention chain's tensors


def _linear(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """``x W^T + b`` with the bias inside the GEMM, on the stored shapes or an ensemble axis."""
    if x.dim() == 2:
        return torch.addmm(bias, x, weight.mT)
    return torch.baddbmm(bias.unsqueeze(-2), x, weight.mT)


def _chain_forward(
    x: Tensor, chain: tuple[Linear, ...], params: list[Tensor], inputs: list[Tensor]
) -> Tensor:
    """Run a small MLP on the table rows; ``inputs`` receives each linear's input."""
    for w, b, relu in chain:
        inputs.append(x)
        x = _linear(x, params[w], params[b])
        if relu:
            x = x.relu_()
    return x


def _chain_backward(
    grad: Tensor,
    chain: tuple[Linear, ...],
    params: list[Tensor],
    inputs: list[Tensor],
    output: Tensor,
    grads: list[Tensor | None],
    need_input_grad: bool,
) -> Tensor | None:
    """Backward of :func:`_chain_forward`: fills ``grads``, returns the input's gradient."""
    for i in range(len(chain) - 1, -1, -1):
        w, b, relu = chain[i]
        if relu:
            # Mask by this layer's ReLU output: the next layer's input, or the chain's output.
            after = inputs[i + 1] if i + 1 < len(chain) else output
            grad = torch.ops.aten.threshold_backward(grad, after, 0)
        x = inputs[i]
        grads[w] = mm(grad.mT, x)
        grads[b] = grad.sum(-2)
        if i > 0 or need_input_grad:
            grad = mm(grad, params[w])
    return grad if need_input_grad else None


def _task_rows(
    params: list[Tensor], layout: CARELayout, saved: dict[str, Any]
) -> tuple[Tensor, Tensor]:
    """Task encodings ``z`` ``(*lead, T, d)`` and attention weights ``w`` ``(*lead, T, K)``."""
    emb = params[layout.embeddings]
    x = emb.relu() if layout.input_relu else emb
    saved["task_inputs"] = task_inputs = []
    z = _chain_forward(x, layout.task_chain, params, task_inputs)
    saved["att_inputs"] = att_inputs = []
    logits = _chain_forward(z, layout.attention_chain, params, att_inputs)
    w = torch.softmax(logits, dim=-1)
    saved["z"], saved["w"], saved["logits"] = z, w, logits
    return z, w


def _forward(
    obs: Tensor, params: list[Tensor], layout: CARELayout, split: bool = False
) -> tuple[Tensor | tuple[Tensor, Tensor], dict]:
    """``[e ; z]`` ``(*lead, B, f + d)``, or with ``split`` ``e`` ``(*lead, B, f)`` and the task
    encodings ``z`` ``(*lead, T, d)``; and what the backward needs."""
    saved: dict[str, Any] = {}
    z, w = _task_rows(params, layout, saved)
    w_in, b_in = (params[i] for i in layout.expert_in)
    w_out, b_out = (params[i] for i in layout.expert_out)
    *lead, batch, obs_dim = obs.shape
    blocks = task_blocks(batch, layout.num_tasks)
    f, d = w_out.shape[-1], z.shape[-1]
    # Each task's first expert layer, scaled by its attention weights, with the bias as an
    # extra input row (against a column of ones in the state: the GEMM adds it, with no
    # broadcast pass over the (B, K h) output, and the backward's GEMM gives its gradient).
    w_aug = torch.cat([w_in.movedim(-3, -2), b_in.unsqueeze(-3)], dim=-3)  # (*lead, obs+1, K, h)
    w_in_t = (w_aug.unsqueeze(-4) * w[..., :, None, :, None]).flatten(-2)  # (*lead, T, obs+1, K h)
    obs_aug = obs.new_empty(*lead, batch, obs_dim + 1)
    obs_aug[..., :obs_dim] = obs
    obs_aug[..., obs_dim] = 1
    hw = per_task_matmul(obs_aug, w_in_t, blocks).relu_()  # (*lead, B, K h) = [w_k ReLU(.)]_k
    e = mm(hw, w_out.flatten(-3, -2))  # (*lead, B, f)
    e_bias = mm(w, b_out)  # (*lead, T, f): the mixed output bias, per task
    saved["hw"], saved["obs_aug"], saved["w_aug"] = hw, obs_aug, w_aug
    if split:
        add_per_task(e, e_bias, blocks)
        return (e, z), saved
    out = obs.new_empty(*lead, batch, f + d)
    # The output is written in place of a concatenation: e, its per-task bias, and z's
    # broadcast over each task's rows.
    add_per_task(e, e_bias, blocks, out=out[..., :f])
    copy_per_task_(out[..., f:], z, blocks)
    return out, saved


def _backward(
    grad_out: Tensor | tuple[Tensor | None, Tensor | None],
    obs: Tensor,
    params: list[Tensor],
    saved: dict[str, Any],
    layout: CARELayout,
    split: bool,
    needs_obs_grad: bool,
    needs_param_grad: tuple[bool, ...],
) -> tuple[Tensor | None, list[Tensor | None]]:
    """Gradients of the observation and of every parameter asked for.

    ``grad_out``: the gradient of ``[e ; z]``, or with ``split`` those of ``e`` and of the task
    encodings (either may be None).
    """
    grads: list[Tensor | None] = [None] * len(params)
    w_out, b_out = (params[i] for i in layout.expert_out)
    z, w, hw = saved["z"], saved["w"], saved["hw"]
    *lead, batch, obs_dim = obs.shape
    blocks = task_blocks(batch, layout.num_tasks)
    k, h, f = w_out.shape[-3:]

    def need(*indices: int) -> bool:
        return any(needs_param_grad[i] for i in indices)

    z_trains = not layout.detach_task_encoding and need(*layout.task_params)
    if split:
        grad_e_rows, grad_z = grad_out
        if not z_trains:
            grad_z = None
    else:
        # The gradient may be a column slice (the critic's [x ; a] input): strided views.
        grad_z = per_task_sum(grad_out[..., f:], blocks) if z_trains else None  # (*lead, T, d)
        grad_e_rows = grad_out[..., :f]  # (*lead, B, f)
    grad_obs = None
    if not layout.detach_state_encoding and grad_e_rows is not None:
        if need(*layout.expert_out):
            grads[layout.expert_out[0]] = mm(hw.mT, grad_e_rows).view(w_out.shape)
        grad_e_bias = per_task_sum(grad_e_rows, blocks)  # (*lead, T, f)
        grad_w = mm(grad_e_bias, b_out.mT)  # (*lead, T, K)
        if need(layout.expert_out[1]):
            grads[layout.expert_out[1]] = mm(w.mT, grad_e_bias)
        att_trains = need(*layout.attention_params) or (
            not layout.detach_task_encoding_in_attention and z_trains
        )
        if need(*layout.expert_in) or att_trains or needs_obs_grad:
            grad_pre = mm(grad_e_rows, w_out.flatten(-3, -2).mT)  # (*lead, B, K h)
            grad_pre = torch.ops.aten.threshold_backward.grad_input(
                grad_pre, hw, 0, grad_input=grad_pre
            )
            obs_aug, w_aug = saved["obs_aug"], saved["w_aug"]
            # Gradient of the scaled first layer and its bias row: (*lead, T, obs + 1, K, h).
            grad_w_in_t = per_task_matmul_backward(
                obs_aug, None, grad_pre, blocks, weight=True, bias=False, input=False
            )[0].view(*lead, layout.num_tasks, obs_dim + 1, k, h)
            if needs_obs_grad:
                w_in_t = w_aug[..., :obs_dim, :, :].unsqueeze(-4) * w[..., :, None, :, None]
                w_in_t = w_in_t.flatten(-2)  # (*lead, T, obs, K h)
                grad_obs = per_task_matmul(grad_pre, w_in_t.mT, blocks).view(obs.shape)
            if need(*layout.expert_in):
                grad_w_aug = (grad_w_in_t * w[..., :, None, :, None]).sum(-4)  # (*lead, o+1, K, h)
                grads[layout.expert_in[0]] = grad_w_aug[..., :obs_dim, :, :].movedim(-2, -3)
                grads[layout.expert_in[1]] = grad_w_aug[..., obs_dim, :, :]
            if att_trains:
                grad_w = grad_w + (grad_w_in_t * w_aug.unsqueeze(-4)).sum((-3, -1))
                # softmax backward
                grad_logits = w * (grad_w - (grad_w * w).sum(-1, keepdim=True))
                grad_za = _chain_backward(
                    grad_logits,
                    layout.attention_chain,
                    params,
                    saved["att_inputs"],
                    saved["logits"],
                    grads,
                    need_input_grad=z_trains and not layout.detach_task_encoding_in_attention,
                )
                if grad_za is not None:
                    grad_z = grad_za if grad_z is None else grad_z + grad_za
    if z_trains and grad_z is not None:
        _chain_backward(
            grad_z,
            layout.task_chain,
            params,
            saved["task_inputs"],
            z,
            grads,
            need_input_grad=False,
        )
    grads = [g if needs_param_grad[i] else None for i, g in enumerate(grads)]
    return grad_obs, grads


@functools.lru_cache(maxsize=64)
def _flat_layout(layout: CARELayout) -> tuple[tuple[int, ...], ...]:
    """The layout as the compiled bodies take it (``csrc/fused.h``): integer tuples."""
    flags = (
        layout.detach_task_encoding,
        layout.detach_task_encoding_in_attention,
        layout.detach_state_encoding,
    )
    head = (
        layout.embeddings,
        int(layout.input_relu),
        *layout.expert_in,
        *layout.expert_out,
        layout.num_tasks,
        *(int(flag) for flag in flags),
    )
    task_chain = tuple(int(v) for linear in layout.task_chain for v in linear)
    attention_chain = tuple(int(v) for linear in layout.attention_chain for v in linear)
    return head, task_chain, attention_chain, layout.task_params, layout.attention_params


def _run(
    obs: Tensor, params: list[Tensor], layout: CARELayout, split: bool
) -> tuple[Tensor | tuple[Tensor, Tensor], Any]:
    """:func:`_forward`, compiled where the extension builds (:mod:`.native`)."""
    ext = native.extension()
    if ext is None:
        return _forward(obs, params, layout, split)
    head, task_chain, attention_chain, _, _ = _flat_layout(layout)
    outs, saved = ext.care_forward(obs, params, head, task_chain, attention_chain, split)
    return (tuple(outs) if split else outs[0]), saved


def _grad(
    grad_out: Tensor | tuple[Tensor | None, Tensor | None],
    obs: Tensor,
    params: list[Tensor],
    saved: Any,
    layout: CARELayout,
    split: bool,
    needs_obs_grad: bool,
    needs_param_grad: tuple[bool, ...],
) -> tuple[Tensor | None, list[Tensor | None]]:
    """:func:`_backward`, compiled where the extension builds; ``saved`` is that run's."""
    if isinstance(saved, dict):  # the Python forward's, even if switched since
        return _backward(
            grad_out, obs, params, saved, layout, split, needs_obs_grad, needs_param_grad
        )
    ext = native.built()  # the compiled forward's (its backward, even if switched off since)
    grad_a, grad_b = grad_out if split else (grad_out, None)
    return ext.care_backward(
        grad_a, grad_b, obs, params, saved, *_flat_layout(layout), split, needs_obs_grad,
        needs_param_grad,
    )  # fmt: skip


class _FusedGroupedCARE(FusedFunction):
    """The CARE encoder as a :class:`~ptsl_torchrl.modules.fused_function.FusedFunction`."""

    @staticmethod
    def run(
        obs: Tensor, params: list[Tensor], layout: CARELayout, split: bool
    ) -> tuple[Tensor | tuple[Tensor, Tensor], Any]:
        return _run(obs, params, layout, split)

    @staticmethod
    def grad(*args: Any) -> tuple[Tensor | None, list[Tensor | None]]:
        return _grad(*args)


def fused_grouped_care(
    obs: Tensor, params: list[Tensor], layout: CARELayout, split: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """CARE's ``[e ; z]`` on a task-grouped batch (the ``grouped_task_ids`` layout).

    Args:
        obs: ``(B, obs_dim)``, rows task-major, ``B >= layout.num_tasks``.
        params: the encoder's tensors, the frozen embeddings included, as ``layout`` indexes.
        layout: see :class:`CARELayout`.
        split: return ``e`` and the task encodings of the ``T`` tasks apart instead of ``z``
            copied onto every row.

    Returns:
        ``(B, feature_dim + task_encoding_dim)``, or with ``split`` ``e`` ``(B, feature_dim)``
        and ``z`` ``(T, task_encoding_dim)``.
    """
    no_graph = layout.detach_state_encoding and layout.detach_task_encoding
    # Nothing to differentiate (acting, target values, or a fully detached output): the kernels
    # run without the function's bookkeeping (see FusedFunction.call); under vmap its rule still
    # batches the ensemble (the kernels write into fresh buffers, which a batched tensor cannot
    # be copied into).
    with torch.no_grad() if no_graph else contextlib.nullcontext():
        return _FusedGroupedCARE.call(obs, params, layout, split)
