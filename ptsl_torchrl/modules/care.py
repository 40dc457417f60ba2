"""CARE: a mixture of state encoders weighted by attention on a language task encoding.

Sodhani, Zhang & Pineau, "Multi-Task Reinforcement Learning with Context-based
Representations", ICML 2021 (https://arxiv.org/abs/2102.06177), §4, as used by the PTSL paper
(Somerville Roberts & Di, ICRA 2024) for CARE and CARE+PTSL. Sizes and wiring follow the
reference code (MixtureofExpertsEncoder with attention-based expert selection):

* task encoder: frozen language embedding ``l_j`` of task ``j``'s description,
  ``ReLU -> Linear(E, 2d) -> ReLU -> Linear(2d, d) -> ReLU`` then an MLP ``d -> d -> d -> d``,
  giving the task encoding ``z_j`` (``d = task_encoding_dim``);
* ``K`` expert encoders of the state, ``f_k(s) = Linear(h, f)(ReLU(Linear(obs, h)(s)))``;
* attention ``w(z_j) = softmax(MLP_{d -> h -> h -> K}(z_j))`` over the experts;
* encoding ``e(s, j) = Σ_k w_k(z_j) f_k(s)`` and output ``[e ; z_j]``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ptsl_torchrl.modules.layers import (
    BatchedLinear,
    by_task_layout,
    check_positive,
    make_mlp,
    xavier_init_,
)

__all__ = ["CAREEncoder", "CARETaskEncoder"]


class CARETaskEncoder(nn.Module):
    """Task encoding ``z_j`` from a frozen table of language embeddings (CARE §4.1).

    ``z_j = MLP(ReLU(Linear(ReLU(Linear(ReLU(l_j))))))`` with the sizes of the reference:
    ``E -> 2d -> d`` projection, then a ``d -> d -> d -> d`` MLP without output activation.
    The leading ReLU on the frozen vector is the reference's too.

    Args:
        task_embeddings: ``(T, E)`` language embeddings, one row per task id; kept as a frozen
            buffer (it is in the state dict but not a parameter).
        task_encoding_dim: ``d``, the size of ``z``.
        hidden_dim: width of the hidden layers of the ``d -> d -> d -> d`` MLP.

    Examples:
        >>> enc = CARETaskEncoder(torch.randn(10, 384), task_encoding_dim=50)
        >>> enc(torch.tensor([0, 3, 3])).shape
        torch.Size([3, 50])
    """

    def __init__(
        self, task_embeddings: Tensor, task_encoding_dim: int = 50, hidden_dim: int = 50
    ) -> None:
        super().__init__()
        if not isinstance(task_embeddings, Tensor) or task_embeddings.dim() != 2:
            raise ValueError(
                "task_embeddings must be a 2-D tensor (num_tasks, embedding_dim), got "
                f"{getattr(task_embeddings, 'shape', type(task_embeddings).__name__)}"
            )
        if not task_embeddings.is_floating_point() or task_embeddings.numel() == 0:
            raise ValueError("task_embeddings must be a non-empty floating-point tensor")
        check_positive(task_encoding_dim=task_encoding_dim, hidden_dim=hidden_dim)
        num_tasks, emb_dim = task_embeddings.shape
        self.num_tasks = num_tasks
        self.out_features = task_encoding_dim
        self.register_buffer("embeddings", task_embeddings.detach().clone().float())
        self.projection = nn.Sequential(
            nn.ReLU(),
            nn.Linear(emb_dim, 2 * task_encoding_dim),
            nn.ReLU(),
            nn.Linear(2 * task_encoding_dim, task_encoding_dim),
            nn.ReLU(),
        )
        xavier_init_(self.projection)
        self.mlp = make_mlp(task_encoding_dim, hidden_dim, task_encoding_dim, 2)

    def encode_all(self) -> Tensor:
        """Task encodings of every task, ``(T, d)``."""
        return self.mlp(self.projection(self.embeddings))

    def forward(self, task_id: Tensor) -> Tensor:
        """Task encoding of each row.

        Args:
            task_id: ``(*B,)`` integer task ids in ``[0, T)``.

        Returns:
            ``(*B, d)``.
        """
        # Encoding the T table rows and then indexing costs T rows of MLP instead of one per
        # sample (T = 10 or 50 against batches of 1280) and gives the same values.
        return self.encode_all()[task_id]


class CAREEncoder(nn.Module):
    """CARE's mixture of ``K`` state encoders with attention on the task encoding (CARE §4.2).

    Output ``[e(s, j) ; z_j]`` with ``e(s, j) = Σ_k softmax(A(z_j))_k f_k(s)``. With the paper's
    sizes (12-d state, ``K = 4``, 50 everywhere) this module has 18,104 parameters outside
    ``task_encoder``, the part the paper's parameter count includes (12,800 in the experts,
    5,304 in the attention network).

    Detach choices of the authors' code (mtrl/agent/components/moe_layer.py and
    mtrl/agent/sac.py), all off by default as in the authors' critic:

    * ``detach_task_encoding_in_attention``: the attention network reads ``z`` detached, so the
      task encoder learns only through the concatenated ``z``. The authors' code meant to do
      this, but a misspelled config key left it off.
    * ``detach_task_encoding``: ``z`` is detached everywhere in this module, so the task encoder
      gets no gradient through it (the authors' actor, whose losses never train the task
      encoder).
    * ``detach_state_encoding``: the mixture output ``e`` is detached, so experts and attention
      get no gradient through it (the authors' actor, whose loss reads a detached encoder
      output because its experts are the critic's).

    Keyword Args:
        obs_dim: state features.
        task_embeddings: ``(T, E)`` language embeddings in task-id order, e.g.
            ``load_task_embeddings(metaworld_task_names("MT10"))``; stored as a frozen buffer.
        num_experts: ``K``.
        hidden_dim: hidden width of the experts and of the attention network.
        feature_dim: size of each expert's output ``e``.
        task_encoding_dim: size of ``z``.
        detach_task_encoding_in_attention: see above.
        detach_task_encoding: see above.
        detach_state_encoding: see above.

    The mixture runs one of two ways, picked from each batch's ids
    (:func:`~ptsl_torchrl.modules.layers.by_task_layout`), with the same values: on a
    task-grouped batch each task's block of rows goes through its own attention-scaled first
    expert layer (one batched matmul over tasks); on any other batch each row gathers its task's
    attention weights and mixed bias from the ``T`` table rows.

    Attributes:
        task_encoder: :class:`CARETaskEncoder` (language projection + MLP); the paper's parameter
            count excludes it.
        out_features: ``feature_dim + task_encoding_dim``.

    Examples:
        >>> enc = CAREEncoder(obs_dim=12, task_embeddings=torch.randn(10, 384))
        >>> enc(torch.randn(32, 12), torch.randint(10, (32,))).shape
        torch.Size([32, 100])
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        task_embeddings: Tensor,
        num_experts: int = 4,
        hidden_dim: int = 50,
        feature_dim: int = 50,
        task_encoding_dim: int = 50,
        detach_task_encoding_in_attention: bool = False,
        detach_task_encoding: bool = False,
        detach_state_encoding: bool = False,
    ) -> None:
        super().__init__()
        check_positive(
            obs_dim=obs_dim,
            num_experts=num_experts,
            hidden_dim=hidden_dim,
            feature_dim=feature_dim,
            task_encoding_dim=task_encoding_dim,
        )
        self.obs_dim = obs_dim
        self.num_experts = num_experts
        self.feature_dim = feature_dim
        self.task_encoding_dim = task_encoding_dim
        self.out_features = feature_dim + task_encoding_dim
        self.detach_task_encoding_in_attention = bool(detach_task_encoding_in_attention)
        self.detach_task_encoding = bool(detach_task_encoding)
        self.detach_state_encoding = bool(detach_state_encoding)

        self.task_encoder = CARETaskEncoder(task_embeddings, task_encoding_dim, hidden_dim)
        # All experts read the same state: layer 1 is one matmul against the K stacked weights.
        self.expert_in = BatchedLinear(num_experts, obs_dim, hidden_dim)
        self.expert_out = BatchedLinear(num_experts, hidden_dim, feature_dim)
        self.attention = make_mlp(task_encoding_dim, hidden_dim, num_experts, 2)

    @property
    def num_tasks(self) -> int:
        """Number of tasks in the embedding table."""
        return self.task_encoder.num_tasks

    def expert_weights(self, task_id: Tensor) -> Tensor:
        """Attention weights over the experts for each row's task.

        Args:
            task_id: ``(*B,)`` integer task ids.

        Returns:
            ``(*B, K)``, non-negative, summing to 1 over the last axis.
        """
        w_all, _ = self._task_tables()
        return _rows(w_all, task_id)

    def _task_tables(self) -> tuple[Tensor, Tensor]:
        """Attention weights ``(T, K)`` and task encodings ``(T, d)`` of every task."""
        z_all = self.task_encoder.encode_all()  # (T, d)
        if self.detach_task_encoding:
            z_all = z_all.detach()
        z_att = z_all.detach() if self.detach_task_encoding_in_attention else z_all
        # The attention depends on the task only, so it is computed once per task (T rows).
        w_all = torch.softmax(self.attention(z_att), dim=-1)  # (T, K)
        return w_all, z_all

    def _grouped_state_encoding(
        self, observation: Tensor, task_id: Tensor, table: Tensor
    ) -> Tensor:
        """``e`` ``(B, f)`` of a task-grouped batch (ids not read); ``table`` is ``[w ; e_bias]``
        of every task, ``(T, K + f)``."""
        w_all, e_bias_all = table.split([self.num_experts, self.feature_dim], dim=-1)
        # Each task's block of P rows is one matmul against its own weights, and the task rows
        # broadcast over the block (no (B, K + f) row table, and each backward is a sum over
        # the block, not a scatter of B rows). Softmax weights are positive, so
        # w_k ReLU(s W_k + b_k) = ReLU(s w_k W_k + w_k b_k): the weights scale the T copies of
        # the small first expert layer instead of the (B, K h) hidden activations, which saves
        # that pass and two in the backward.
        num_tasks = self.num_tasks
        inp = self.expert_in
        scale = w_all[:, None, :, None]  # (T, 1, K, 1)
        w_in = (inp.weight.transpose(0, 1)[None] * scale).flatten(-2)  # (T, obs, K h)
        b_in = (inp.bias[None, None] * scale).flatten(-2)  # (T, 1, K h)
        obs = observation.reshape(num_tasks, observation.shape[0] // num_tasks, self.obs_dim)
        hw = torch.relu(torch.baddbmm(b_in, obs, w_in))  # (T, P, K h) = [w_k h_k]_k
        e = hw @ self.expert_out.weight.flatten(0, 1) + e_bias_all[:, None]  # (T, P, f)
        return e.reshape(-1, self.feature_dim)

    def _gathered_state_encoding(
        self, observation: Tensor, task_id: Tensor, table: Tensor
    ) -> Tensor:
        """``e`` ``(B, f)`` of any batch: one gather picks each row's weights and mixed bias."""
        w, e_bias = _rows(table, task_id).split([self.num_experts, self.feature_dim], dim=-1)
        h = torch.relu(self.expert_in.forward_shared(observation))  # (B, K, h)
        hw = (h * w.unsqueeze(-1)).flatten(-2)  # (B, K h)
        return hw @ self.expert_out.weight.flatten(0, 1) + e_bias  # (B, f)

    def forward(self, observation: Tensor, task_id: Tensor) -> Tensor:
        """Encode the state of each row with its task's mixture of experts.

        Args:
            observation: ``(*B, obs_dim)``.
            task_id: ``(*B,)`` integer task ids in ``[0, T)``.

        Returns:
            ``(*B, feature_dim + task_encoding_dim)``: ``[e ; z]``.
        """
        ids = task_id.reshape(-1)
        w_all, z_all = self._task_tables()
        # e = Σ_k w_k (h_k W_k + b_k) = [w_1 h_1, ..., w_K h_K] [W_1; ...; W_K] + Σ_k w_k b_k:
        # the weighted sum over experts happens inside one (K h -> f) matmul, with no per-expert
        # outputs to permute and reduce, and the bias term depends on the task only, so it is
        # mixed on the T table rows.
        e_bias_all = w_all @ self.expert_out.bias  # (T, f)
        # One operand for both tables: the gradient that comes back for it is one dense tensor.
        table = torch.cat([w_all, e_bias_all], dim=-1)  # (T, K + f)
        e = by_task_layout(
            ids,
            self.num_tasks,
            self._grouped_state_encoding,
            self._gathered_state_encoding,
            (observation.reshape(-1, self.obs_dim), ids, table),
        )
        if self.detach_state_encoding:
            e = e.detach()
        z = _rows(z_all, ids)  # detached in the table if detach_task_encoding
        out = torch.cat([e, z], dim=-1)
        return out.view(*task_id.shape, self.out_features)


def _rows(table: Tensor, task_id: Tensor) -> Tensor:
    """``table[task_id]``, ``(T, n) -> (*B, n)``."""
    # index_select rather than advanced indexing: its backward is an index_add, several times
    # faster on CPU than the accumulating index_put of ``table[task_id]``.
    rows = table.index_select(0, task_id.reshape(-1))
    return rows.reshape(*task_id.shape, table.shape[-1])
