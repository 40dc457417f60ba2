"""Small building blocks shared by the expert, module and head architectures.

``BatchedLinear`` holds ``M`` independent affine maps as one ``(M, in, out)`` weight tensor, the
layout used by CARE's experts, Soft Modularization's modules and the per-task output heads. It
never copies a weight per sample: a shared input goes through one matmul against all members at
once, and a per-member input goes through one batched matmul over the member axis.

Task-grouped batches
--------------------
A batch of ``B`` rows is *task-grouped* when its task ids, read in row-major order, are
task-major with ``B / T`` rows of every task (:func:`grouped_task_ids`): a task-balanced replay
sample, or an acting batch of one env per task (ids ``0..T-1``). Per-task computations then
reshape the rows to ``(T, B / T, ·)`` and run one batched matmul over the tasks.
:func:`by_task_layout` decides this *from the ids themselves*, at every call: a batch that is
not grouped (shuffled, unbalanced, any other order) takes the general path and gets the same
values. In eager mode the check is one comparison of the ids and one host read of its result;
under ``torch.compile`` both paths are traced and ``torch.cond`` picks one at run time, so the
check neither breaks the graph nor recompiles. The ids must not be ``vmap``-ped over (SACLoss
vmaps its critics over their parameters only).

A CUDA graph can hold neither the host read nor a data-dependent branch: while a CUDA stream is
being captured (``torch.cuda.is_current_stream_capturing()``, the SAC update recorded with
``cudagraphs``), both paths run and ``torch.where`` keeps the grouped one where the check holds,
so the recorded graph is right for any ids.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "BatchedLinear",
    "by_task_layout",
    "check_positive",
    "grouped_task_ids",
    "is_task_grouped",
    "make_mlp",
    "xavier_init_",
]


def grouped_task_ids(
    batch_size: int, num_tasks: int, *, device: torch.device | str | None = None
) -> Tensor:
    """Task-major ids with counts as equal as possible.

    The first ``batch_size % num_tasks`` tasks get ``batch_size // num_tasks + 1`` rows, the
    other tasks ``batch_size // num_tasks``. When ``num_tasks`` divides ``batch_size`` this is
    the task-grouped layout (see the module docstring).

    Args:
        batch_size: ``B``.
        num_tasks: ``T``.
        device: device of the result.

    Returns:
        ``(B,)`` int64 task ids.

    Examples:
        >>> grouped_task_ids(7, 3)
        tensor([0, 0, 0, 1, 1, 2, 2])
    """
    if batch_size < 0 or num_tasks < 1:
        raise ValueError(
            f"batch_size must be >= 0 and num_tasks >= 1, got {batch_size} and {num_tasks}"
        )
    per_task, extra = divmod(batch_size, num_tasks)
    counts = torch.full((num_tasks,), per_task, dtype=torch.long, device=device)
    counts[:extra] += 1
    return torch.repeat_interleave(torch.arange(num_tasks, device=device), counts)


def is_task_grouped(task_id: Tensor, num_tasks: int) -> Tensor | None:
    """Whether ``task_id`` is task-grouped: task-major with ``B / T`` rows of every task.

    Args:
        task_id: ids of any shape, read in flattened (row-major) order.
        num_tasks: ``T``.

    Returns:
        ``None`` when the shape alone rules the layout out (``B`` is zero or not a multiple of
        ``T``), else a 0-d bool tensor on the ids' device (no host synchronisation).
    """
    flat = task_id.reshape(-1)
    batch = flat.shape[0]
    if batch == 0 or batch % num_tasks != 0:
        return None
    tasks = torch.arange(num_tasks, device=flat.device)
    return (flat.view(num_tasks, batch // num_tasks) == tasks[:, None]).all()


def by_task_layout(
    task_id: Tensor,
    num_tasks: int,
    grouped: Callable[..., Tensor],
    general: Callable[..., Tensor],
    operands: Sequence[Tensor],
) -> Tensor:
    """``grouped(*operands)`` if ``task_id`` is task-grouped, else ``general(*operands)``.

    Both functions must compute the same values on a grouped batch (``grouped`` may assume the
    layout; ``general`` must be right for any ids) and return one new tensor (not a view of an
    operand) of the same shape and dtype. See the module docstring for how the check runs in
    eager mode and under ``torch.compile``.

    Args:
        task_id: the batch's ids, any shape.
        num_tasks: ``T``.
        grouped: the task-grouped path.
        general: the path for any ids.
        operands: the tensors both functions take.

    Returns:
        What the chosen function returns.
    """
    flag = is_task_grouped(task_id, num_tasks)
    if flag is None:
        return general(*operands)
    if torch.cuda.is_available() and torch.cuda.is_current_stream_capturing():
        return torch.where(flag, grouped(*operands), general(*operands))
    if torch.compiler.is_compiling():
        return torch.cond(flag, grouped, general, tuple(operands))
    return grouped(*operands) if bool(flag) else general(*operands)


def check_positive(**values: int) -> None:
    """Raise a ``ValueError`` naming the first argument that is not a positive integer.

    Args:
        **values: argument name -> value, checked in order.

    Raises:
        ValueError: if a value is not an ``int`` >= 1 (``bool`` is rejected too).
    """
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer (>= 1), got {value!r}")


def xavier_init_(module: nn.Module) -> None:
    """Initialise every ``nn.Linear`` in ``module`` as the authors' code does.

    This follows ``weight_init`` in the authors' mtrl/agent/utils.py: linears with a bias get a
    Xavier-uniform weight and a zero bias. ``BatchedLinear`` members are initialised by their
    own ``reset_parameters`` (Xavier per member slice, zero bias). Bias-free linears are not
    touched here: they only occur in the PTSL backbone, which zeroes them itself.

    Args:
        module: any module; it is modified in place.
    """
    for sub in module.modules():
        if isinstance(sub, nn.Linear) and sub.bias is not None:
            nn.init.xavier_uniform_(sub.weight)
            nn.init.zeros_(sub.bias)
        elif isinstance(sub, BatchedLinear):
            sub.reset_parameters()


def make_mlp(in_dim: int, hidden_dim: int, out_dim: int, num_hidden: int) -> nn.Sequential:
    """A ReLU MLP with ``num_hidden`` hidden layers of width ``hidden_dim`` and a linear output.

    This is the reference's ``build_mlp``: ``num_hidden = 0`` gives a single ``Linear``.

    Args:
        in_dim: input features.
        hidden_dim: width of every hidden layer.
        out_dim: output features (no activation on the output).
        num_hidden: number of hidden layers (>= 0).

    Returns:
        An ``nn.Sequential`` mapping ``(*B, in_dim)`` to ``(*B, out_dim)``, Xavier/zero initialised.
    """
    if isinstance(num_hidden, bool) or not isinstance(num_hidden, int) or num_hidden < 0:
        raise ValueError(f"num_hidden must be a non-negative integer, got {num_hidden!r}")
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(num_hidden):
        layers += [nn.Linear(width, hidden_dim), nn.ReLU()]
        width = hidden_dim
    layers.append(nn.Linear(width, out_dim))
    mlp = nn.Sequential(*layers)
    xavier_init_(mlp)
    return mlp


class BatchedLinear(nn.Module):
    """``M`` independent affine maps ``y_m = x_m W_m + b_m`` stored as one weight tensor.

    The weight has shape ``(M, in_features, out_features)`` (row vector times matrix, as in the
    authors' batched expert linears, mtrl/agent/components/moe_layer.py) and the bias
    ``(M, out_features)``. Each member slice is Xavier-uniform initialised, biases are zero (as
    in the authors' code: mtrl/agent/utils.py weight_init).

    Two ways to call it:

    * ``forward(x)`` with ``x`` of shape ``(*B, M, in)``: member ``m`` is applied to
      ``x[..., m, :]`` (one batched matmul over the member axis);
    * ``forward_shared(x)`` with ``x`` of shape ``(*B, in)``: every member is applied to the same
      input (one plain matmul against the ``(in, M * out)`` concatenation of the members).

    Args:
        num_members: ``M``, the number of experts / modules / heads.
        in_features: input features of every member.
        out_features: output features of every member.
        bias: whether each member has a bias.

    Examples:
        >>> layer = BatchedLinear(4, 12, 50)
        >>> layer.forward_shared(torch.randn(32, 12)).shape
        torch.Size([32, 4, 50])
        >>> layer(torch.randn(32, 4, 12)).shape
        torch.Size([32, 4, 50])
    """

    def __init__(
        self, num_members: int, in_features: int, out_features: int, bias: bool = True
    ) -> None:
        super().__init__()
        check_positive(num_members=num_members, in_features=in_features, out_features=out_features)
        self.num_members = num_members
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features))
        if bias:
            self.bias = nn.Parameter(torch.empty(num_members, out_features))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform per member slice (fan-in ``in``, fan-out ``out``), zero bias."""
        # nn.init.xavier_uniform_ would read the fans of a 3-D tensor as (size(1) * out,
        # size(0) * out); each member is its own (in, out) matrix, so compute the bound directly.
        bound = math.sqrt(6.0 / (self.in_features + self.out_features))
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.zero_()

    def forward(self, x: Tensor) -> Tensor:
        """Apply member ``m`` to ``x[..., m, :]``.

        Args:
            x: ``(*B, M, in_features)``.

        Returns:
            ``(*B, M, out_features)``.
        """
        # einsum lowers to one bmm with the member axis as the batch axis: no weight is copied
        # per sample, unlike broadcasting (*B, M, 1, in) @ (M, in, out).
        y = torch.einsum("...mi,mio->...mo", x, self.weight)
        if self.bias is not None:
            y = y + self.bias
        return y

    def forward_shared(self, x: Tensor) -> Tensor:
        """Apply every member to the same input.

        Args:
            x: ``(*B, in_features)``.

        Returns:
            ``(*B, M, out_features)``.
        """
        m, i, o = self.weight.shape
        w = self.weight.permute(1, 0, 2).reshape(i, m * o)  # (in, M * out)
        bias = None if self.bias is None else self.bias.reshape(m * o)
        # linear takes the (M * out, in) weight as a transposed view (no copy) and, outside
        # torch.vmap, adds the bias inside the matmul (addmm) rather than in a second pass.
        y = nn.functional.linear(x, w.t(), bias)  # (*B, M * out)
        return y.unflatten(-1, (m, o))  # (*B, M, out)

    def extra_repr(self) -> str:
        return (
            f"num_members={self.num_members}, in_features={self.in_features}, "
            f"out_features={self.out_features}, bias={self.bias is not None}"
        )
