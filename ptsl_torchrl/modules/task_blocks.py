"""Per-task operations on a task-grouped batch, as one or two blocks of equal per-task counts.

The ``"grouped"`` layout (:func:`~ptsl_torchrl.modules.grouped_task_ids`) is task-major with
counts as equal as possible: the first ``B mod T`` tasks have ``B // T + 1`` rows, the others
``B // T``. That is at most two blocks in each of which every task has the same number of rows
``P``, so a block's rows reshape to ``(tasks, P, d)`` and each per-task operation is one batched
kernel per block: one call when ``T`` divides ``B`` (MT10 at batch 1280), two when it does not
(MT50 at batch 1280, the paper's setting), never one per task.

Tensors carry the rows on axis ``-2``, after any leading (ensemble) axes, ``(*lead, B, d)``;
per-task tables carry the tasks after them, ``(*lead, T, ...)``. The batched kernels take a
block as ``(lead tasks, P, d)`` (:func:`split_rows`) against ``(lead tasks, ...)`` tables
(:func:`split_tasks`); :func:`join_rows` and :func:`join_tasks` put per-block results back
together. With one block every step is a view, the same operations a single batched call
needs. With two and a leading axis a block is not a view of the whole (its rows are not
adjacent across the ensemble members), so it is copied; the copies are of narrow tensors.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "TaskBlock",
    "add_per_task",
    "copy_per_task_",
    "join_rows",
    "join_tasks",
    "per_task_matmul",
    "per_task_matmul_backward",
    "per_task_sum",
    "split_rows",
    "split_tasks",
    "task_blocks",
]


class TaskBlock(NamedTuple):
    """``num_tasks`` consecutive tasks with ``per_task`` rows each, and where they sit."""

    tasks: slice  # their task ids
    rows: slice  # their rows
    num_tasks: int
    per_task: int


@functools.lru_cache(maxsize=64)
def task_blocks(batch: int, num_tasks: int) -> tuple[TaskBlock, ...]:
    """The grouped layout of ``batch`` rows over ``num_tasks`` tasks as blocks of equal counts.

    Raises:
        ValueError: if a task would have no row (``batch < num_tasks``).
    """
    per_task, extra = divmod(batch, num_tasks)
    if per_task < 1:
        raise ValueError(f"a grouped batch needs a row per task: {batch} rows, {num_tasks} tasks")
    if extra == 0:
        return (TaskBlock(slice(0, num_tasks), slice(0, batch), num_tasks, per_task),)
    head = extra * (per_task + 1)
    return (
        TaskBlock(slice(0, extra), slice(0, head), extra, per_task + 1),
        TaskBlock(slice(extra, num_tasks), slice(head, batch), num_tasks - extra, per_task),
    )


def split_rows(x: Tensor, blocks: tuple[TaskBlock, ...]) -> list[Tensor]:
    """``x`` ``(*lead, B, d)`` as one ``(lead tasks, P, d)`` tensor per block."""
    d = x.shape[-1]
    if len(blocks) == 1:
        return [x.reshape(-1, blocks[0].per_task, d)]
    return [x[..., block.rows, :].reshape(-1, block.per_task, d) for block in blocks]


def split_tasks(
    table: Tensor, blocks: tuple[TaskBlock, ...], lead: tuple[int, ...]
) -> list[Tensor]:
    """A per-task table ``(*lead, T, *rest)`` as one ``(lead tasks, *rest)`` tensor per block."""
    rest = table.shape[len(lead) + 1 :]
    if len(blocks) == 1:
        return [table.reshape(-1, *rest)]
    axes = (slice(None),) * len(lead)
    return [table[(*axes, block.tasks)].reshape(-1, *rest) for block in blocks]


def join_rows(parts: list[Tensor], blocks: tuple[TaskBlock, ...], lead: tuple[int, ...]) -> Tensor:
    """Inverse of :func:`split_rows`: ``(lead tasks, P, n)`` per block -> ``(*lead, B, n)``."""
    n = parts[0].shape[-1]
    if len(blocks) == 1:
        return parts[0].view(*lead, -1, n)
    out = parts[0].new_empty(*lead, blocks[-1].rows.stop, n)
    for part, block in zip(parts, blocks, strict=True):
        out[..., block.rows, :] = part.view(*lead, -1, n)
    return out


def join_tasks(parts: list[Tensor], blocks: tuple[TaskBlock, ...], lead: tuple[int, ...]) -> Tensor:
    """Inverse of :func:`split_tasks`: ``(lead tasks, *rest)`` per block -> ``(lead T, *rest)``."""
    if len(blocks) == 1:
        return parts[0]
    rest = parts[0].shape[1:]
    tables = [
        part.view(*lead, block.num_tasks, *rest) for part, block in zip(parts, blocks, strict=True)
    ]
    return torch.cat(tables, dim=len(lead)).view(-1, *rest)


def per_task_matmul(
    x: Tensor, weights: Tensor, blocks: tuple[TaskBlock, ...], bias: Tensor | None = None
) -> Tensor:
    """Each row times its task's matrix: ``(*lead, B, d) x (*lead, T, d, n) -> (*lead, B, n)``.

    ``bias``: ``(*lead, T, n)``, added to every row of its task inside the kernel.
    """
    if len(blocks) == 1:  # the common case, inline: one batched call
        xs = x.reshape(-1, blocks[0].per_task, x.shape[-1])
        ws = weights.reshape(-1, *weights.shape[-2:])
        if bias is None:
            y = torch.bmm(xs, ws)
        else:
            y = torch.baddbmm(bias.reshape(-1, 1, bias.shape[-1]), xs, ws)
        return y.view(*x.shape[:-1], -1)
    lead = x.shape[:-2]
    xs, ws = split_rows(x, blocks), split_tasks(weights, blocks, lead)
    if bias is None:
        parts = [torch.bmm(a, w) for a, w in zip(xs, ws, strict=True)]
    else:
        bs = split_tasks(bias.unsqueeze(-2), blocks, lead)
        parts = [torch.baddbmm(b, a, w) for b, a, w in zip(bs, xs, ws, strict=True)]
    return join_rows(parts, blocks, lead)


def per_task_matmul_backward(
    x: Tensor,
    weights: Tensor | None,
    grad: Tensor,
    blocks: tuple[TaskBlock, ...],
    *,
    weight: bool,
    bias: bool,
    input: bool,
) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """The gradients of :func:`per_task_matmul` asked for, from the output's gradient ``grad``.

    ``weights`` is only read for the input's gradient (it may be None without it).

    Returns:
        The weights' ``(lead T, d, n)``, the bias's ``(lead T, n)`` and the input's
        ``(*lead, B, d)`` gradient, each None unless asked for.
    """
    lead = x.shape[:-2]
    d, n = x.shape[-1], grad.shape[-1]
    if len(blocks) == 1:  # the common case, inline: one batched call per gradient
        per_task = blocks[0].per_task
        g = grad.reshape(-1, per_task, n)
        grad_w = torch.bmm(x.reshape(-1, per_task, d).mT, g) if weight else None
        grad_b = g.sum(-2) if bias else None
        grad_x = None
        if input:
            grad_x = torch.bmm(g, weights.reshape(-1, d, n).mT).view(*lead, -1, d)
        return grad_w, grad_b, grad_x
    gs = split_rows(grad, blocks)
    grad_w = grad_b = grad_x = None
    if weight:
        parts = [torch.bmm(a.mT, g) for a, g in zip(split_rows(x, blocks), gs, strict=True)]
        grad_w = join_tasks(parts, blocks, lead)
    if bias:
        grad_b = join_tasks([g.sum(-2) for g in gs], blocks, lead)
    if input:
        ws = split_tasks(weights.mT, blocks, lead)
        grad_x = join_rows([torch.bmm(g, w) for g, w in zip(gs, ws, strict=True)], blocks, lead)
    return grad_w, grad_b, grad_x


def per_task_sum(x: Tensor, blocks: tuple[TaskBlock, ...]) -> Tensor:
    """Per task, the sum of its rows: ``(*lead, B, d) -> (*lead, T, d)`` (``x`` may be strided)."""
    if len(blocks) == 1:
        return x.unflatten(-2, (blocks[0].num_tasks, -1)).sum(-2)
    parts = [x[..., b.rows, :].unflatten(-2, (b.num_tasks, -1)).sum(-2) for b in blocks]
    return torch.cat(parts, dim=-2)


def add_per_task(
    y: Tensor, terms: Tensor, blocks: tuple[TaskBlock, ...], out: Tensor | None = None
) -> Tensor:
    """``y + terms[task of row]``, written into ``out`` (a view may be strided) or into ``y``.

    ``y`` and ``out`` ``(*lead, B, n)``, ``terms`` ``(*lead, T, n)``.
    """
    out = y if out is None else out
    if len(blocks) == 1:
        t = blocks[0].num_tasks
        torch.add(y.unflatten(-2, (t, -1)), terms.unsqueeze(-2), out=out.unflatten(-2, (t, -1)))
        return out
    for b in blocks:
        rows = y[..., b.rows, :].unflatten(-2, (b.num_tasks, -1))
        dest = out[..., b.rows, :].unflatten(-2, (b.num_tasks, -1))
        torch.add(rows, terms[..., b.tasks, None, :], out=dest)
    return out


def copy_per_task_(out: Tensor, table: Tensor, blocks: tuple[TaskBlock, ...]) -> Tensor:
    """``out = table[task of row]`` in place: ``out`` ``(*lead, B, n)`` (a view may be strided)."""
    if len(blocks) == 1:
        out.unflatten(-2, (blocks[0].num_tasks, -1)).copy_(table.unsqueeze(-2))
        return out
    for b in blocks:
        out[..., b.rows, :].unflatten(-2, (b.num_tasks, -1)).copy_(table[..., b.tasks, None, :])
    return out
