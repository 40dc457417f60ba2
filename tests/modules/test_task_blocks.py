"""Tests for the per-task block operations of the fused stacks."""

from __future__ import annotations

import itertools

import pytest
import torch

from ptsl_torchrl.modules import grouped_task_ids
from ptsl_torchrl.modules.task_blocks import (
    add_per_task,
    copy_per_task_,
    join_rows,
    join_tasks,
    per_task_matmul,
    per_task_matmul_backward,
    per_task_sum,
    split_rows,
    split_tasks,
    task_blocks,
)

T = 5


@pytest.mark.parametrize("batch", [T, 3 * T, 3 * T + 2, 4 * T - 1])
def test_blocks_cover_the_grouped_layout(batch):
    ids = grouped_task_ids(batch, T)
    blocks = task_blocks(batch, T)
    assert len(blocks) == (1 if batch % T == 0 else 2)
    assert blocks[0].tasks.start == 0 and blocks[-1].tasks.stop == T
    assert blocks[0].rows.start == 0 and blocks[-1].rows.stop == batch
    for block in blocks:
        assert block.rows.stop - block.rows.start == block.num_tasks * block.per_task
        assert block.tasks.stop - block.tasks.start == block.num_tasks
        want = torch.arange(block.tasks.start, block.tasks.stop).repeat_interleave(block.per_task)
        assert torch.equal(ids[block.rows], want)
    for first, second in itertools.pairwise(blocks):
        assert first.tasks.stop == second.tasks.start and first.rows.stop == second.rows.start


def test_blocks_need_a_row_per_task():
    with pytest.raises(ValueError, match="a row per task"):
        task_blocks(T - 1, T)


def _per_row(table, ids, lead):
    """``table[..., ids, ...]``: each row's entry of a per-task table."""
    return table[(slice(None),) * len(lead) + (ids,)]


@pytest.mark.parametrize("lead", [(), (2,)], ids=["plain", "ensemble"])
@pytest.mark.parametrize("batch", [3 * T, 3 * T + 2])
def test_operations_match_per_row_references(batch, lead):
    g = torch.Generator().manual_seed(0)
    ids = grouped_task_ids(batch, T)
    blocks = task_blocks(batch, T)
    x = torch.randn(*lead, batch, 4, dtype=torch.float64, generator=g)
    w = torch.randn(*lead, T, 4, 3, dtype=torch.float64, generator=g)
    b = torch.randn(*lead, T, 3, dtype=torch.float64, generator=g)
    grad = torch.randn(*lead, batch, 3, dtype=torch.float64, generator=g)
    w_rows, b_rows = _per_row(w, ids, lead), _per_row(b, ids, lead)  # (*lead, B, 4, 3), (.., 3)

    want = (x.unsqueeze(-2) @ w_rows).squeeze(-2)
    torch.testing.assert_close(per_task_matmul(x, w, blocks), want)
    torch.testing.assert_close(per_task_matmul(x, w, blocks, bias=b), want + b_rows)
    # A transposed (strided) table, as the backward passes.
    torch.testing.assert_close(
        per_task_matmul(grad, w.mT, blocks), (grad.unsqueeze(-2) @ w_rows.mT).squeeze(-2)
    )

    # Split and joined back: the identity; per block, a batched product (the weight gradient).
    torch.testing.assert_close(join_rows(split_rows(x, blocks), blocks, lead), x)
    torch.testing.assert_close(
        join_tasks(split_tasks(w, blocks, lead), blocks, lead), w.reshape(-1, 4, 3)
    )
    one_hot = torch.nn.functional.one_hot(ids, T).to(x)  # (B, T)
    outer = torch.einsum("bt,...bi,...bj->...tij", one_hot, x, grad)
    parts = [
        torch.bmm(a.mT, g)
        for a, g in zip(split_rows(x, blocks), split_rows(grad, blocks), strict=True)
    ]
    torch.testing.assert_close(join_tasks(parts, blocks, lead), outer.reshape(-1, 4, 3))
    torch.testing.assert_close(per_task_sum(x, blocks), torch.einsum("bt,...bi->...ti", one_hot, x))
    # Column slices, as a gradient of a part of the output comes.
    wide = torch.randn(*lead, batch, 7, dtype=torch.float64, generator=g)
    torch.testing.assert_close(
        per_task_sum(wide[..., 2:5], blocks),
        torch.einsum("bt,...bi->...ti", one_hot, wide[..., 2:5]),
    )

    y = grad.clone()
    assert add_per_task(y, b, blocks) is y
    torch.testing.assert_close(y, grad + b_rows)
    out = torch.zeros(*lead, batch, 7, dtype=torch.float64)
    add_per_task(grad, b, blocks, out=out[..., 1:4])
    torch.testing.assert_close(out[..., 1:4], grad + b_rows)
    assert not out[..., [0, 4, 5, 6]].any()
    copy_per_task_(out[..., 4:], b, blocks)
    torch.testing.assert_close(out[..., 4:], b_rows)


@pytest.mark.parametrize("lead", [(), (2,)], ids=["plain", "ensemble"])
@pytest.mark.parametrize("batch", [3 * T, 3 * T + 2])
def test_matmul_backward_matches_autograd(batch, lead):
    g = torch.Generator().manual_seed(1)
    blocks = task_blocks(batch, T)
    x = torch.randn(*lead, batch, 4, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(*lead, T, 4, 3, dtype=torch.float64, generator=g, requires_grad=True)
    b = torch.randn(*lead, T, 3, dtype=torch.float64, generator=g, requires_grad=True)
    grad = torch.randn(*lead, batch, 3, dtype=torch.float64, generator=g)
    want = torch.autograd.grad(per_task_matmul(x, w, blocks, bias=b), (w, b, x), grad)
    got = per_task_matmul_backward(x, w, grad, blocks, weight=True, bias=True, input=True)
    torch.testing.assert_close(got[0], want[0].reshape(-1, 4, 3))
    torch.testing.assert_close(got[1], want[1].reshape(-1, 3))
    torch.testing.assert_close(got[2], want[2])
    # Only what is asked for; the weights are not read without the input's gradient.
    only = per_task_matmul_backward(x, None, grad, blocks, weight=False, bias=True, input=False)
    assert only[0] is None and only[2] is None
    torch.testing.assert_close(only[1], want[1].reshape(-1, 3))
