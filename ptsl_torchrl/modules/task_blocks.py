"""Per-task operations on a task-grouped batch, as one or two blocks of equal per-task counts.

The ``"grouped"`` layout (:func:`~ptsl_torchrl.modules.grouped_task_ids`) is task-major with
counts as equal as possible: the first ``B mod T`` tasks have ``B // T + 1`` rows, the others
``B // T``. That is at most two blocks in each of which every task has the same number of rows
``P``, so a block's rows reshape to ``(tasks, P, d)`` and each per-task operation is one batched
kernel per block: one call when ``T`` divides ``B`` (MT10 at batch 1280), two when it does not
(MT50 at batch 1280, the paper's setting), never one per task.

Tensors carry the rows on axis ``-2``, after any leading (ensemble) axes, ``(*lead, B, d)``;
per-task tensors carry the tasks there, ``(*lead, T, ...)``. With a leading axis, a block of
two is not a view of the whole (its rows are not adjacent across the ensemble members), so its
rows are copied for the batched kernels; the copies are of the narrow per-task tensors.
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
    "per_task_matmul",
    "per_task_outer",
    "per_task_sum",
    "task_blocks",
]


class TaskBlock(NamedTuple):
    """Tasks ``[task_start, task_stop)``, each with ``per_task`` rows, from row ``row_start`` on."""

    task_start: int
    task_stop: int
    row_start: int
    row_stop: int
    per_task: int

    @property
    def num_tasks(self) -> int:
        return self.task_stop - self.task_start

    @property
    def rows(self) -> slice:
        return slice(self.row_start, self.row_stop)

    @property
    def tasks(self) -> slice:
        return slice(self.task_start, self.task_stop)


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
        return (TaskBlock(0, num_tasks, 0, batch, per_task),)
    head = extra * (per_task + 1)
    return (
        TaskBlock(0, extra, 0, head, per_task + 1),
        TaskBlock(extra, num_tasks, head, batch, per_task),
    )


def _rows(x: Tensor, block: TaskBlock, whole: bool) -> Tensor:
    """A block's rows as ``(lead tasks, P, d)`` (a view for the whole batch, else a copy)."""
    part = x if whole else x[..., block.rows, :]
    return part.reshape(-1, block.per_task, x.shape[-1])


def _block_view(x: Tensor, block: TaskBlock, whole: bool) -> Tensor:
    """A block's rows as ``(*lead, tasks, P, d)``: always a view (splitting the row axis)."""
    part = x if whole else x[..., block.rows, :]
    return part.unflatten(-2, (block.num_tasks, block.per_task))


def _tasks(table: Tensor, block: TaskBlock, whole: bool) -> Tensor:
    """A block's per-task matrices ``(*lead, T, a, b)`` as ``(lead tasks, a, b)``."""
    part = table if whole else table[..., block.tasks, :, :]
    return part.reshape(-1, *table.shape[-2:])


def per_task_matmul(
    x: Tensor, weights: Tensor, blocks: tuple[TaskBlock, ...], bias: Tensor | None = None
) -> Tensor:
    """Each row times its task's matrix: ``(*lead, B, d) x (*lead, T, d, n) -> (*lead, B, n)``.

    ``bias``: ``(*lead, T, n)``, added to every row of its task inside the kernel.
    """
    *lead, batch, _ = x.shape
    n = weights.shape[-1]
    whole = len(blocks) == 1
    out = None if whole else x.new_empty(*lead, batch, n)
    for block in blocks:
        xs, ws = _rows(x, block, whole), _tasks(weights, block, whole)
        if bias is None:
            y = torch.bmm(xs, ws)
        else:
            b = bias if whole else bias[..., block.tasks, :]
            y = torch.baddbmm(b.reshape(-1, 1, n), xs, ws)
        if whole:
            return y.view(*lead, batch, n)
        out[..., block.rows, :] = y.view(*lead, -1, n)
    return out


def per_task_outer(a: Tensor, b: Tensor, blocks: tuple[TaskBlock, ...]) -> Tensor:
    """Per task, the sum over its rows of ``a_r^T b_r``: ``(*lead, T, d_a, d_b)``.

    The gradient of :func:`per_task_matmul`'s weights (``a`` its input, ``b`` the output's
    gradient).
    """
    lead = a.shape[:-2]
    whole = len(blocks) == 1
    parts = [
        torch.bmm(_rows(a, block, whole).mT, _rows(b, block, whole)).view(
            *lead, block.num_tasks, a.shape[-1], b.shape[-1]
        )
        for block in blocks
    ]
    return parts[0] if whole else torch.cat(parts, dim=-3)


def per_task_sum(x: Tensor, blocks: tuple[TaskBlock, ...]) -> Tensor:
    """Per task, the sum of its rows: ``(*lead, B, d) -> (*lead, T, d)``."""
    if len(blocks) == 1:
        return _block_view(x, blocks[0], True).sum(-2)
    return torch.cat([_block_view(x, block, False).sum(-2) for block in blocks], dim=-2)


def add_per_task(
    y: Tensor, terms: Tensor, blocks: tuple[TaskBlock, ...], out: Tensor | None = None
) -> Tensor:
    """``y + terms[task of row]``, written into ``out`` (a view may be strided) or into ``y``.

    ``y`` and ``out`` ``(*lead, B, n)``, ``terms`` ``(*lead, T, n)``.
    """
    out = y if out is None else out
    if len(blocks) == 1:
        whole = blocks[0]
        rows, dest = _block_view(y, whole, True), _block_view(out, whole, True)
        torch.add(rows, terms.unsqueeze(-2), out=dest)
        return out
    for block in blocks:
        torch.add(
            _block_view(y, block, False),
            terms[..., block.tasks, None, :],
            out=_block_view(out, block, False),
        )
    return out


def copy_per_task_(out: Tensor, table: Tensor, blocks: tuple[TaskBlock, ...]) -> Tensor:
    """``out = table[task of row]`` in place: ``out`` ``(*lead, B, n)`` (a view may be strided)."""
    if len(blocks) == 1:
        _block_view(out, blocks[0], True).copy_(table.unsqueeze(-2))
        return out
    for block in blocks:
        _block_view(out, block, False).copy_(table[..., block.tasks, None, :])
    return out
