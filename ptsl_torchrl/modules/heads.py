"""Multi-head MLP: a shared trunk with per-task last layers (MT-MH-SAC).

Two multi-head SAC baselines are in use, and ``task_layers`` selects either:

* ``task_layers=1``: every task shares the hidden layers and owns its output layer (Meta-World+'s
  MT-MH-SAC).
* ``task_layers=2``: each task also owns the last hidden layer, ``H -> H -> out`` per task, as
  mtrl's multi-head SAC, whose shared trunk has one more layer (``num_layers=4`` at width 400:
  10.5 M parameters on MT10, counted the paper's way).

No path copies a weight matrix per sample: the output heads are computed for all ``T`` tasks in
one matmul (the output is small, ``T * out_dim`` columns) and each row keeps its own task's
slice; per-task hidden layers are :class:`~ptsl_torchrl.modules.TaskLinear` (one batched matmul
on a task-grouped batch, per-task buckets otherwise).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ptsl_torchrl.modules.layers import BatchedLinear, check_positive, make_mlp
from ptsl_torchrl.modules.ptsl import TaskLinear

__all__ = ["MultiHeadMLP"]


class MultiHeadMLP(nn.Module):
    """Shared ReLU trunk followed by one linear output head per task.

    ``y = W_{task} · h(x) + b_{task}`` where ``h`` is ``num_layers`` hidden ReLU layers of width
    ``hidden_dim`` shared by every task.

    Keyword Args:
        in_dim: input features.
        hidden_dim: width of the hidden layers.
        num_layers: number of shared hidden layers (0: the heads read the input directly).
        out_dim: features of each head.
        num_tasks: ``T``, one head per task.
        task_layers: per-task layers at the end, the output head included: 1 (the head only) or
            more (``task_layers - 1`` per-task ``H -> H`` ReLU layers before the head).

    Attributes:
        trunk: the shared layers, ``(*B, in_dim) -> (*B, hidden_dim)`` (identity if
            ``num_layers == 0``).
        heads: ``BatchedLinear(T, hidden_dim, out_dim)``.

    Examples:
        >>> net = MultiHeadMLP(in_dim=12, hidden_dim=64, num_layers=2, out_dim=8, num_tasks=10)
        >>> net(torch.randn(5, 12), torch.randint(10, (5,))).shape
        torch.Size([5, 8])
    """

    def __init__(
        self,
        *,
        in_dim: int,
        hidden_dim: int,
        num_layers: int,
        out_dim: int,
        num_tasks: int,
        task_layers: int = 1,
    ) -> None:
        super().__init__()
        check_positive(
            in_dim=in_dim,
            hidden_dim=hidden_dim,
            out_dim=out_dim,
            num_tasks=num_tasks,
            task_layers=task_layers,
        )
        if task_layers > 1 and num_layers == 0:
            raise ValueError("per-task hidden layers (task_layers > 1) need num_layers >= 1")
        if isinstance(num_layers, bool) or not isinstance(num_layers, int) or num_layers < 0:
            raise ValueError(f"num_layers must be a non-negative integer, got {num_layers!r}")
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.num_tasks = num_tasks
        if num_layers == 0:
            self.trunk: nn.Module = nn.Identity()
            head_in = in_dim
        else:
            # make_mlp ends with a Linear; the trunk's last hidden layer needs its ReLU as well.
            self.trunk = nn.Sequential(
                *make_mlp(in_dim, hidden_dim, hidden_dim, num_layers - 1), nn.ReLU()
            )
            head_in = hidden_dim
        self.task_hidden = nn.ModuleList(
            TaskLinear(num_tasks, hidden_dim, hidden_dim) for _ in range(task_layers - 1)
        )
        for layer in self.task_hidden:  # each task's matrix as a Linear layer's: Xavier, 0 bias
            with torch.no_grad():
                for weight in layer.weight:
                    nn.init.xavier_uniform_(weight)
                layer.bias.zero_()
        self.heads = BatchedLinear(num_tasks, head_in, out_dim)

    def forward(self, x: Tensor, task_id: Tensor) -> Tensor:
        """Run the trunk and the head of each row's task.

        Args:
            x: ``(*B, in_dim)``.
            task_id: ``(*B,)`` integer task ids in ``[0, T)``.

        Returns:
            ``(*B, out_dim)``.
        """
        h = self.trunk(x)  # (*B, H)
        for layer in self.task_hidden:
            flat = layer(h.reshape(-1, h.shape[-1]), task_id.reshape(-1))  # (B, H)
            h = torch.relu(flat).reshape(h.shape)
        all_heads = self.heads.forward_shared(h)  # (*B, T, out)
        index = task_id[..., None, None].expand(*task_id.shape, 1, self.out_dim)  # (*B, 1, out)
        return torch.gather(all_heads, -2, index).squeeze(-2)  # (*B, out)
