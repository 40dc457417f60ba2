"""Projected Task-Specific Layers (PTSL): a shared MLP plus low-rank per-task branches.

Somerville Roberts & Di, *Projected Task-Specific Layers for Multi-Task Reinforcement Learning*,
ICRA 2024 (https://arxiv.org/abs/2309.08776), §III "Method". Every layer ``i`` of an
``N + 1``-layer network computes, for a sample of task ``j``,

    y_i = f( SH^i(x_i) + P_up^i( TS^i_j( g_i ) ) ),      g_i = P_down^i(x_i)   (no residual)

with ``f`` = ReLU on hidden layers and identity on the output layer (applied *after* the sum),
``SH^i`` a shared linear layer, ``P_down``/``P_up`` bias-free projections to and from the
task-specific dimension ``D`` and ``TS^i_j`` task ``j``'s affine map. The authors' code, which
this module follows by default, differs from the paper's text in two places (both options):

* residual modes mix three terms, ``P_down^i x_i``, ``P_down^{i-1} x_{i-1}`` and the previous
  task output ``TS^{i-1}_j(.)``; the paper's ``g`` has only the first and the last
  (``residual_previous_projection=False``);
* projections are zero-initialised and task weights ``N(0, 1)`` (the paper only says
  "projections initialised to zero"), so at init the network *is* its shared trunk.

Per-task computation
--------------------
The task-specific affine maps are stored as one ``(T, d_in, d_out)`` tensor. How they are
applied is decided from each batch's ids (:func:`~ptsl_torchrl.modules.layers.by_task_layout`),
once per forward for all layers:

* a **task-grouped** batch (task-major, ``B / T`` rows of every task: a task-balanced replay
  sample, or one env per task when acting) runs every task branch as one batched matmul over
  ``(T, B / T, ·)``;
* **any other** batch goes through fixed-size per-task buckets (:func:`_bucket_plan`): rows are
  placed in their task's bucket, each chunk of a bucket is multiplied by its task's weight (one
  batched matmul over the chunks) and the rows are put back in order. Shapes are static (at
  most ``ceil(B / c) + T`` chunks of ``c`` rows) and no ``(B, d_in, d_out)`` weight tensor is
  built.

Both give the values of the per-sample computation ``x_b W_{task_b} + b_{task_b}``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, get_args

import torch
from torch import Tensor, nn

from ptsl_torchrl.modules.layers import by_task_layout

__all__ = [
    "PTSLBackbone",
    "Residual",
    "TaskLinear",
    "use_down_projection",
    "use_up_projection",
]

#: Residual connection between task-specific layers (paper §III-C.3).
Residual = Literal["none", "sum", "learnable_sum", "learnable_projection"]

RESIDUALS: tuple[str, ...] = get_args(Residual)


def use_down_projection(in_features: int, ptsl_dim: int, num_tasks: int) -> bool:
    """The paper's project-or-not rule for a layer's input (paper §III-C.2; ties project).

    With a projection the task branch costs ``I·D + T·(D·D + D)`` parameters, without it
    ``T·(I·D + D)`` (``TS_j`` then reads the layer input directly).
    """
    d = ptsl_dim
    return in_features * d + num_tasks * (d + 1) * d <= num_tasks * (in_features + 1) * d


def use_up_projection(out_features: int, ts_in: int, ptsl_dim: int, num_tasks: int) -> bool:
    """The project-or-not rule for a layer's output (ties project).

    With a projection ``O·D + T·(d_in·D + D)``, without it ``T·(d_in·O + O)``, where ``d_in`` is
    the task branch's input size (``D``, or the layer input when there is no down projection).
    """
    d = ptsl_dim
    return out_features * d + num_tasks * (ts_in + 1) * d <= num_tasks * (ts_in + 1) * out_features


def _check_choice(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def _check_positive(**values: int) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer (>= 1), got {value!r}")


# --------------------------------------------------------------------------------------------
# The general path: a static-shape bucket plan computed once per forward, shared by all layers.


def bucket_chunk_size(batch_size: int, num_tasks: int) -> int:
    """Chunk size ``c`` of the bucketed path for a batch of ``B`` rows and ``T`` tasks.

    Each task's rows are padded to a multiple of ``c``: at most ``T·(c - 1)`` padding rows and
    ``ceil(B / c) + T`` chunks (weight copies). ``c ≈ B / (4T)`` keeps both small: at most about
    ``B / 4`` padding rows and ``5T`` chunks.
    """
    return max(1, math.ceil(batch_size / (4 * num_tasks)))


def _bucket_plan(task_id: Tensor, num_tasks: int) -> tuple[Tensor, Tensor, Tensor, int]:
    """Where each row goes in the padded per-task buckets.

    Args:
        task_id: ``(B,)`` int64 ids in ``[0, T)``.
        num_tasks: ``T``.

    Returns:
        ``(slot, source, chunk_task, chunk)``: ``slot`` ``(B,)`` is each row's position in the
        padded buffer, ``source`` ``(M·c,)`` the row each buffer position reads (padding reads
        row 0; its output is never used), ``chunk_task`` ``(M,)`` the task of each chunk of
        ``c = chunk`` consecutive buffer rows.
    """
    batch = task_id.shape[0]
    chunk = bucket_chunk_size(batch, num_tasks)
    # Static upper bound on the chunk count: every task wastes at most chunk - 1 rows.
    num_chunks = math.ceil((batch + num_tasks * (chunk - 1)) / chunk)
    tasks = torch.arange(num_tasks, device=task_id.device)
    match = task_id[:, None] == tasks  # (B, T)
    counts = match.sum(0)  # (T,)
    # Rank of each row among the rows of its task (0-based), without sorting.
    rank = (match.cumsum(0) - 1).gather(1, task_id[:, None]).squeeze(1)  # (B,)
    padded = (counts + chunk - 1) // chunk * chunk  # (T,) bucket sizes
    ends = padded.cumsum(0)  # (T,)
    slot = (ends - padded)[task_id] + rank  # (B,)
    rows = torch.arange(batch, device=task_id.device)
    source = torch.zeros(num_chunks * chunk, dtype=torch.long, device=task_id.device)
    source = source.scatter(0, slot, rows)  # (M * c,)
    starts = torch.arange(num_chunks, device=task_id.device) * chunk  # (M,)
    # Chunks past the last bucket are padding; clamp them onto a valid task.
    chunk_task = (ends[None, :] <= starts[:, None]).sum(1).clamp(max=num_tasks - 1)  # (M,)
    return slot, source, chunk_task, chunk


class TaskLinear(nn.Module):
    """``T`` affine maps ``y = x W_j + b_j`` selected per row by task id.

    Weight ``(T, in_features, out_features)`` (row vector times matrix), bias
    ``(T, out_features)``. Initialised as the authors' code does: weight ``N(0, 1)``,
    bias zero.

    Args:
        num_tasks: ``T``.
        in_features: ``d_in``.
        out_features: ``d_out``.
    """

    def __init__(self, num_tasks: int, in_features: int, out_features: int) -> None:
        super().__init__()
        _check_positive(num_tasks=num_tasks, in_features=in_features, out_features=out_features)
        self.num_tasks = num_tasks
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(num_tasks, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_tasks, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Weight ``N(0, 1)``, bias zero."""
        with torch.no_grad():
            self.weight.normal_()
            self.bias.zero_()

    def forward(self, x: Tensor, task_id: Tensor) -> Tensor:
        """Row ``b`` through task ``task_id[b]``'s map (grouped or bucketed, from the ids).

        Args:
            x: ``(B, d_in)``.
            task_id: ``(B,)`` integer ids in ``[0, T)``.

        Returns:
            ``(B, d_out)``.
        """
        ids = task_id.long()
        return by_task_layout(
            ids,
            self.num_tasks,
            lambda x, ids: self.forward_grouped(x),
            lambda x, ids: self.forward_bucketed(x, _bucket_plan(ids, self.num_tasks)),
            (x, ids),
        )

    def forward_grouped(self, x: Tensor) -> Tensor:
        """Rows of a task-grouped batch (task-major, ``B / T`` rows per task; ids not read).

        Args:
            x: ``(B, d_in)``.

        Returns:
            ``(B, d_out)``.
        """
        t = self.num_tasks
        y = torch.baddbmm(
            self.bias[:, None, :], x.reshape(t, x.shape[0] // t, self.in_features), self.weight
        )  # (T, B/T, d_out)
        return y.reshape(-1, self.out_features)

    def forward_bucketed(self, x: Tensor, plan: tuple[Tensor, Tensor, Tensor, int]) -> Tensor:
        """Arbitrary ids through the padded per-task buckets of ``plan`` (see ``_bucket_plan``).

        Args:
            x: ``(B, d_in)``.
            plan: the output of ``_bucket_plan`` for this batch's ids.

        Returns:
            ``(B, d_out)``.
        """
        slot, source, chunk_task, chunk = plan
        # index_select rather than x[source]: its backward is an index_add, several times
        # faster on CPU than the accumulating index_put of advanced indexing.
        xb = x.index_select(0, source).reshape(-1, chunk, self.in_features)  # (M, c, d_in)
        y = torch.baddbmm(
            self.bias.index_select(0, chunk_task)[:, None, :],
            xb,
            self.weight.index_select(0, chunk_task),
        )  # (M, c, d_out)
        return y.reshape(-1, self.out_features).index_select(0, slot)  # (B, d_out)

    def extra_repr(self) -> str:
        return (
            f"num_tasks={self.num_tasks}, in_features={self.in_features}, "
            f"out_features={self.out_features}"
        )


class PTSLBackbone(nn.Module):
    """The PTSL network: ``N + 1`` PTSL layers ``in_dim -> H -> ... -> H -> out_dim``.

    Paper §III (Fig. 2); the layout follows the authors' code:

    * ``shared_projection=True`` (all main results): one ``P*_down`` (``H -> D``) and one
      ``P*_up`` (``D -> H``) per network, used by every hidden layer. The first layer's down
      projection ``P^0_down`` (``I -> D``) and the last layer's up projection ``P^N_up``
      (``D -> O``) are kept or dropped by the project-or-not rule
      (:func:`use_down_projection`, :func:`use_up_projection`): with ``O = 8`` or ``1`` the last
      layer never has one, so ``TS^N_j`` maps ``D -> O``; with CARE's ``I = 100/104`` the first
      layer has ``P^0_down``, with a raw 12-d state it has not.
    * ``shared_projection=False`` (ablation): every layer owns the projections the rule picks.

    Residual modes (paper §III-C.3), for layers ``i >= 1``, with ``xd_i = P_down^i(x_i)`` and
    ``td_{i-1}`` the previous task branch output (before its up projection):

    ========================  ===========================================  ==================
    ``residual``              task-branch input                            extra parameters
    ========================  ===========================================  ==================
    ``"none"``                ``xd_i``                                     0
    ``"sum"``                 ``xd_i + xd_{i-1} + td_{i-1}``               0
    ``"learnable_sum"``       ``a0·xd_i + a1·xd_{i-1} + a2·td_{i-1}``      3 (init 1/3 each)
    ``"learnable_projection"`` ``P_g [xd_i; xd_{i-1}; td_{i-1}]``          ``3·D²`` (zero init)
    ========================  ===========================================  ==================

    ``residual_previous_projection=False`` drops the ``xd_{i-1}`` term (the paper's ``g``):
    ``"learnable_sum"`` then has 2 scalars (init 1/2) and ``P_g`` is ``D × 2D``. Residuals need
    every task branch to live in ``R^D`` (a down projection at layer 0 for the three-term form,
    an up projection on every hidden layer).

    Initialisation (the authors' code): shared layers Xavier-uniform with zero bias, all
    projections and ``P_g`` zero, task weights ``N(0, 1)``, task biases zero. So at init the
    output equals the shared trunk's, and only ``P*_down`` and the last task biases get a
    gradient at the first step (with independent projections, the hidden task branches get
    exactly zero gradient for ever).

    Keyword Args:
        in_dim: ``I``.
        out_dim: ``O``.
        num_tasks: ``T``.
        hidden_dim: ``H``.
        num_layers: ``N``, the number of hidden layers (``N + 1`` PTSL layers, ``N >= 1``).
        ptsl_dim: ``D``, the task-specific dimension.
        shared_projection: one ``P*_down``/``P*_up`` per network (``True``) or per layer.
        residual: one of ``"none"``, ``"sum"``, ``"learnable_sum"``, ``"learnable_projection"``.
        residual_previous_projection: include ``xd_{i-1}`` in the residual (authors' code).

    Shapes:
        ``forward(x (*B, I), task_id (*B,)) -> (*B, O)``.

    Examples:
        >>> net = PTSLBackbone(in_dim=100, out_dim=8, num_tasks=10, hidden_dim=326, ptsl_dim=50)
        >>> net(torch.randn(4, 100), torch.tensor([0, 3, 3, 9])).shape
        torch.Size([4, 8])
    """

    def __init__(
        self,
        *,
        in_dim: int,
        out_dim: int,
        num_tasks: int,
        hidden_dim: int,
        num_layers: int = 3,
        ptsl_dim: int = 50,
        shared_projection: bool = True,
        residual: Residual = "none",
        residual_previous_projection: bool = True,
    ) -> None:
        super().__init__()
        _check_positive(
            in_dim=in_dim,
            out_dim=out_dim,
            num_tasks=num_tasks,
            hidden_dim=hidden_dim,
            num_layers=num_layers,
            ptsl_dim=ptsl_dim,
        )
        _check_choice("residual", residual, RESIDUALS)
        if not isinstance(shared_projection, bool):
            raise ValueError(f"shared_projection must be True or False, got {shared_projection!r}")
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.num_tasks = num_tasks
        self.hidden_dim = hidden_dim
        self.num_layers = num_layers
        self.ptsl_dim = ptsl_dim
        self.shared_projection = shared_projection
        self.residual = residual
        self.residual_previous_projection = bool(residual_previous_projection)

        d, t = ptsl_dim, num_tasks
        dims = [in_dim] + [hidden_dim] * num_layers + [out_dim]
        last = num_layers
        self.shared = nn.ModuleList(nn.Linear(dims[i], dims[i + 1]) for i in range(last + 1))
        # Projections live in one dict so that a shared one is registered exactly once (a
        # tensor registered under two names would be split into two by SACLoss's parameter
        # stacking). _down_keys[i] / _up_keys[i] name layer i's projection, or None.
        self.projections = nn.ModuleDict()
        self._down_keys: list[str | None] = []
        self._up_keys: list[str | None] = []
        if shared_projection:
            self.projections["down"] = nn.Linear(hidden_dim, d, bias=False)
            self.projections["up"] = nn.Linear(d, hidden_dim, bias=False)
        ts_dims: list[tuple[int, int]] = []
        for i in range(last + 1):
            n_in, n_out = dims[i], dims[i + 1]
            if shared_projection and i > 0:
                down = "down"
            elif use_down_projection(n_in, d, t):
                down = f"down_{i}"
                self.projections[down] = nn.Linear(n_in, d, bias=False)
            else:
                down = None
            ts_in = d if down is not None else n_in
            if shared_projection and i < last:
                up = "up"
            elif use_up_projection(n_out, ts_in, d, t):
                up = f"up_{i}"
                self.projections[up] = nn.Linear(d, n_out, bias=False)
            else:
                up = None
            self._down_keys.append(down)
            self._up_keys.append(up)
            ts_dims.append((ts_in, d if up is not None else n_out))
        self.task_specific = nn.ModuleList(TaskLinear(t, a, b) for a, b in ts_dims)

        self.residual_weights: nn.Parameter | None = None
        self.residual_projection: nn.Linear | None = None
        if residual != "none":
            self._check_residual_shapes(ts_dims)
            terms = 3 if self.residual_previous_projection else 2
            if residual == "learnable_sum":
                self.residual_weights = nn.Parameter(torch.full((terms,), 1.0 / terms))
            elif residual == "learnable_projection":
                self.residual_projection = nn.Linear(terms * d, d, bias=False)
        self.reset_parameters()

    def _check_residual_shapes(self, ts_dims: list[tuple[int, int]]) -> None:
        d = self.ptsl_dim
        needs_first_down = self.residual_previous_projection
        if needs_first_down and self._down_keys[0] is None:
            raise ValueError(
                f"residual={self.residual!r} mixes the previous layer's projected input, but the "
                f"first layer has no down projection (in_dim={self.in_dim} is small enough that "
                "the project-or-not rule skips it); use residual='none' or "
                "residual_previous_projection=False"
            )
        if any(ts_in != d for ts_in, _ in ts_dims[1:]) or any(
            ts_out != d for _, ts_out in ts_dims[:-1]
        ):
            raise ValueError(
                f"residual={self.residual!r} needs every task branch after the first to read, and "
                f"every hidden one to output, ptsl_dim={d} features (down and up projections on "
                "the hidden layers)"
            )

    def reset_parameters(self) -> None:
        """Re-initialise as the authors' code does (see the class docstring)."""
        with torch.no_grad():
            for layer in self.shared:
                nn.init.xavier_uniform_(layer.weight)
                layer.bias.zero_()
            for proj in self.projections.values():
                proj.weight.zero_()
            for ts in self.task_specific:
                ts.reset_parameters()
            if self.residual_weights is not None:
                self.residual_weights.fill_(1.0 / self.residual_weights.numel())
            if self.residual_projection is not None:
                self.residual_projection.weight.zero_()

    def _projection(self, key: str | None) -> nn.Module | None:
        return None if key is None else self.projections[key]

    def _mix(self, xd: Tensor, xd_prev: Tensor, td_prev: Tensor) -> Tensor:
        """Residual input of a task branch (layers ``i >= 1``)."""
        terms = [xd, xd_prev, td_prev] if self.residual_previous_projection else [xd, td_prev]
        if self.residual == "sum":
            return torch.stack(terms).sum(0)
        if self.residual == "learnable_sum":
            w = self.residual_weights
            return sum(w[k] * term for k, term in enumerate(terms))
        return self.residual_projection(torch.cat(terms, dim=-1))  # learnable_projection

    def forward(self, x: Tensor, task_id: Tensor) -> Tensor:
        """Run the network.

        Args:
            x: ``(*B, in_dim)``.
            task_id: ``(*B,)`` integer ids in ``[0, T)``.

        Returns:
            ``(*B, out_dim)``.
        """
        batch_shape = x.shape[:-1]
        if task_id.shape != batch_shape:
            raise ValueError(
                f"task_id must have the batch shape of x, {tuple(batch_shape)}; "
                f"got {tuple(task_id.shape)}"
            )
        h = x.reshape(-1, x.shape[-1])  # (B, I)
        ids = task_id.reshape(-1).long()  # (B,)
        out = by_task_layout(ids, self.num_tasks, self._grouped, self._bucketed, (h, ids))
        return out.reshape(*batch_shape, self.out_dim)

    def _grouped(self, h: Tensor, ids: Tensor) -> Tensor:
        return self._layers(h, lambda ts, xin: ts.forward_grouped(xin))

    def _bucketed(self, h: Tensor, ids: Tensor) -> Tensor:
        plan = _bucket_plan(ids, self.num_tasks)
        return self._layers(h, lambda ts, xin: ts.forward_bucketed(xin, plan))

    def _layers(self, h: Tensor, task_branch: Callable[[TaskLinear, Tensor], Tensor]) -> Tensor:
        """The ``N + 1`` layers on ``h`` ``(B, I)``, ``task_branch(ts, x)`` applying ``TS^i``."""
        xd_prev: Tensor | None = None
        td_prev: Tensor | None = None
        for i, (shared, ts) in enumerate(zip(self.shared, self.task_specific, strict=True)):
            down = self._projection(self._down_keys[i])
            up = self._projection(self._up_keys[i])
            xd = h if down is None else down(h)  # (B, d_in of TS^i)
            xin = xd
            if i > 0 and self.residual != "none":
                xin = self._mix(xd, xd_prev, td_prev)
            td = task_branch(ts, xin)
            # The activation comes after the sum; the task branch itself has none.
            y = shared(h) + (td if up is None else up(td))  # (B, n_out)
            h = torch.relu(y) if i < self.num_layers else y
            xd_prev, td_prev = xd, td
        return h

    def shared_trunk(self, x: Tensor) -> Tensor:
        """The shared layers alone (what the network computes at init), ``(*B, I) -> (*B, O)``."""
        h = x
        for i, layer in enumerate(self.shared):
            h = layer(h)
            if i < self.num_layers:
                h = torch.relu(h)
        return h

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, out_dim={self.out_dim}, num_tasks={self.num_tasks}, "
            f"hidden_dim={self.hidden_dim}, num_layers={self.num_layers}, "
            f"ptsl_dim={self.ptsl_dim}, shared_projection={self.shared_projection}, "
            f"residual={self.residual!r}"
        )
