"""Pure tensor modules: ``forward(observation | features, task_id) -> Tensor``, leading ``*B``.

Architectures: PTSL (:class:`PTSLBackbone`), CARE (:class:`CAREEncoder`), Soft Modularization
(:class:`SoftModActor`, :class:`SoftModQNet`), multi-head (:class:`MultiHeadMLP`) and the plain
shared MLP of MT-SAC (:class:`SharedMLP`). ``ptsl_torchrl.models`` wraps them by key.

Per-task weights and task-grouped batches
-----------------------------------------
PTSL's task-specific layers and CARE's mixture pick each row's weights by task id. Every call
checks the ids (:func:`by_task_layout`): a **task-grouped** batch (task-major with ``B / T`` rows
of every task, :func:`grouped_task_ids`; a task-balanced replay sample, or an acting batch with
one env per task) runs one batched matmul over the tasks; **any other** batch takes an index
path (per-task buckets with static shapes for PTSL, a row gather of the ``T`` task rows for
CARE) that never builds a ``(B, d_in, d_out)`` weight tensor. Both give the same values, so no
caller declares anything. The check works under ``torch.vmap`` over parameters (SACLoss's twin
critics) and under ``torch.compile`` (``torch.cond``, one graph for both paths).
"""

from __future__ import annotations

from ptsl_torchrl.modules.care import CAREEncoder, CARETaskEncoder
from ptsl_torchrl.modules.heads import MultiHeadMLP
from ptsl_torchrl.modules.layers import (
    BatchedLinear,
    by_task_layout,
    grouped_task_ids,
    is_task_grouped,
    make_mlp,
)
from ptsl_torchrl.modules.mlp import SharedMLP, TaskOneHot
from ptsl_torchrl.modules.ptsl import PTSLBackbone, TaskLinear
from ptsl_torchrl.modules.softmod import (
    LearnedTaskEncoder,
    SoftModActor,
    SoftModQNet,
    SoftModularizedMLP,
)
from ptsl_torchrl.modules.task_embeddings import load_task_embeddings, metaworld_task_names

__all__ = [
    "BatchedLinear",
    "CAREEncoder",
    "CARETaskEncoder",
    "LearnedTaskEncoder",
    "MultiHeadMLP",
    "PTSLBackbone",
    "SharedMLP",
    "SoftModActor",
    "SoftModQNet",
    "SoftModularizedMLP",
    "TaskLinear",
    "TaskOneHot",
    "by_task_layout",
    "grouped_task_ids",
    "is_task_grouped",
    "load_task_embeddings",
    "make_mlp",
    "metaworld_task_names",
]
