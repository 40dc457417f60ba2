"""One full multi-task SAC update: critic, actor, temperature, then the target networks.

Shared by the training recipe and the update benchmark, so that what is timed is what trains.

The default order is the paper's code's (facebookresearch/mtrl ``mtrl/agent/sac.py``
``Agent.update``): the critic takes its step first, then the actor loss is computed with the
*updated* critic, then α takes its step from the actor's log-probabilities, then the targets
move. No term is computed twice: the critic loss, the actor loss and the α loss are the three
pieces of :class:`~ptsl_torchrl.objectives.MultiTaskSACLoss`, called one after the other.
``order="joint"`` is TorchRL's usual alternative (one forward, the three losses summed, one
backward, all optimizers step), where the actor sees the critic from before its step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.optim import Adam, Optimizer
from torchrl.objectives import SoftUpdate

from ptsl_torchrl.objectives import MultiTaskSACLoss

__all__ = ["ORDERS", "SACOptimizers", "make_sac_optimizers", "make_sac_update"]

UpdateOrder = Literal["sequential", "joint"]
ORDERS: tuple[str, ...] = ("sequential", "joint")


class SACOptimizers(NamedTuple):
    """The three optimizers of a SAC update.

    Attributes:
        actor: over the actor's parameters.
        critic: over the Q networks' parameters (every Q copy, encoders included).
        alpha: over ``log_alpha``; ``None`` when α is fixed.
    """

    actor: Optimizer
    critic: Optimizer
    alpha: Optimizer | None

    def zero_grad(self) -> None:
        """Sets every gradient to ``None``."""
        for optimizer in self:
            if optimizer is not None:
                optimizer.zero_grad(set_to_none=True)

    def state_dict(self) -> dict[str, dict]:
        """State of the three optimizers, for checkpoints."""
        return {name: opt.state_dict() for name, opt in self._asdict().items() if opt is not None}

    def load_state_dict(self, state_dict: dict[str, dict]) -> None:
        """Restores what :meth:`state_dict` returned."""
        for name, opt in self._asdict().items():
            if opt is not None:
                opt.load_state_dict(state_dict[name])


def _trainable(params: TensorDictBase) -> list[nn.Parameter]:
    return [p for p in params.values(include_nested=True, leaves_only=True) if p.requires_grad]


def make_sac_optimizers(
    loss: MultiTaskSACLoss,
    *,
    actor_lr: float = 3e-4,
    critic_lr: float = 3e-4,
    alpha_lr: float = 3e-4,
    betas: tuple[float, float] = (0.9, 0.999),
    fused: bool | None = None,
) -> SACOptimizers:
    """Adam optimizers for the actor, the critic and the temperatures (paper setting: 3e-4 each).

    Adam is per-parameter, so one critic optimizer over the critic and its encoders is the same as
    separate optimizers with equal settings (the paper's code keeps a separate one for CARE's
    task encoder, with the same learning rate and betas).

    The fused Adam kernel updates all of an optimizer's tensors in one call. Per-task
    architectures hold many small parameter tensors (CARE+PTSL: 39 per network, MT-SAC: 8), and
    the default implementation pays a few element-wise kernel launches per tensor, so fusing is
    what keeps the optimizer's cost proportional to the parameter count rather than to the
    tensor count. The result is the same update up to floating-point rounding.

    Args:
        loss: the loss module whose parameters are optimized.

    Keyword Args:
        actor_lr: learning rate of the actor.
        critic_lr: learning rate of the Q networks.
        alpha_lr: learning rate of ``log_alpha``.
        betas: Adam's betas, for all three.
        fused: use Adam's fused implementation; ``None`` (default) fuses when every parameter is
            a floating-point tensor on a device that has the fused kernel (CPU, CUDA).

    Returns:
        The three optimizers (``alpha`` is ``None`` when the loss has ``fixed_alpha=True``).

    Raises:
        ValueError: a learning rate is not positive.
    """
    for name, lr in (("actor_lr", actor_lr), ("critic_lr", critic_lr), ("alpha_lr", alpha_lr)):
        if not lr > 0:
            raise ValueError(f"{name} must be > 0, got {lr!r}.")
    groups = {
        "actor": (_trainable(loss.actor_network_params), actor_lr),
        "critic": (_trainable(loss.qvalue_network_params), critic_lr),
    }
    if isinstance(loss.log_alpha, nn.Parameter):
        groups["alpha"] = ([loss.log_alpha], alpha_lr)
    if fused is None:
        fused = all(_fusable(p) for params, _ in groups.values() for p in params)
    optimizers = {
        name: Adam(params, lr=lr, betas=betas, fused=bool(fused))
        for name, (params, lr) in groups.items()
    }
    return SACOptimizers(
        actor=optimizers["actor"], critic=optimizers["critic"], alpha=optimizers.get("alpha")
    )


def _fusable(param: torch.Tensor) -> bool:
    return param.is_floating_point() and param.device.type in ("cpu", "cuda")


def make_sac_update(
    loss: MultiTaskSACLoss,
    optimizers: SACOptimizers,
    target_updater: SoftUpdate,
    *,
    order: UpdateOrder = "sequential",
    compile: bool = False,
    compile_mode: str | None = None,
) -> Callable[[TensorDictBase], TensorDictBase]:
    """Builds ``update(batch) -> metrics``, one gradient step of everything.

    Args:
        loss: the multi-task SAC loss.
        optimizers: from :func:`make_sac_optimizers`.
        target_updater: the loss's :class:`~torchrl.objectives.SoftUpdate`.

    Keyword Args:
        order: ``"sequential"`` (paper's code: critic step, then actor loss with the new critic,
            then α) or ``"joint"`` (one backward of the summed losses).
        compile: wrap the update in ``torch.compile`` (worth it on a GPU; slower on small CPUs).
        compile_mode: ``mode`` passed to ``torch.compile``.

    Returns:
        A callable taking a batch (batch size ``[B]``, keys of :class:`MultiTaskSACLoss`) and
        returning a detached tensordict of batch size ``[]`` with the loss's output keys. It
        does not synchronise: reading a value (``.item()``) does.

    Raises:
        ValueError: unknown ``order``.
    """
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}.")

    def sequential(batch: TensorDictBase) -> TensorDictBase:
        task_id = loss.task_ids(batch)
        # 1. critic
        loss_qvalue, _ = loss.qvalue_v2_loss(batch)
        optimizers.critic.zero_grad(set_to_none=True)
        loss_qvalue.backward()
        optimizers.critic.step()
        # 2. actor, against the critic that just stepped (its parameters are detached here)
        loss_actor, metadata = loss.actor_loss(batch)
        optimizers.actor.zero_grad(set_to_none=True)
        loss_actor.backward()
        optimizers.actor.step()
        # 3. temperatures, from the actor's (detached) log-probabilities; the α reported is the
        # one the critic and actor losses used, as in the joint order
        log_prob = metadata["log_prob"]
        statistics = loss.task_statistics(log_prob, task_id)
        loss_alpha = loss._reduce_loss(loss.alpha_loss(log_prob, task_id), tensordict=batch)
        if optimizers.alpha is not None:
            optimizers.alpha.zero_grad(set_to_none=True)
            loss_alpha.backward()
            optimizers.alpha.step()
        # 4. targets
        target_updater.step()
        return TensorDict(
            {
                "loss_actor": loss_actor.detach(),
                "loss_qvalue": loss_qvalue.detach(),
                "loss_alpha": loss_alpha.detach(),
                **statistics,
            },
            batch_size=[],
        )

    def joint(batch: TensorDictBase) -> TensorDictBase:
        out = loss(batch)
        optimizers.zero_grad()
        total = out["loss_actor"] + out["loss_qvalue"]
        if optimizers.alpha is not None:
            total = total + out["loss_alpha"]
        total.backward()
        for optimizer in optimizers:
            if optimizer is not None:
                optimizer.step()
        target_updater.step()
        return out.detach()

    step = sequential if order == "sequential" else joint
    if compile:
        step = torch.compile(step, mode=compile_mode)
    return step
