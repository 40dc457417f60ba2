"""One full multi-task SAC update: critic, actor, temperature, then the target networks.

Shared by the training recipe and the update benchmark, so that what is timed is what trains.

The default order is the paper's code's (facebookresearch/mtrl ``mtrl/agent/sac.py``
``Agent.update``): the critic takes its step first, then the actor loss is computed with the
*updated* critic, then α takes its step from the actor's log-probabilities, then the targets
move. No term is computed twice: the critic loss, the actor loss and the α loss are the three
pieces of :class:`~ptsl_torchrl.objectives.MultiTaskSACLoss`, called one after the other.
``order="joint"`` is TorchRL's usual alternative (one forward, the three losses summed, one
backward, all optimizers step), where the actor sees the critic from before its step.

``compile=True`` hands the whole update function to ``torch.compile``: the losses and their
backward graphs (AOTAutograd), the three optimizer steps (traced as foreach Adam, which
inductor fuses; the fused Adam kernel is not traced) and the soft target update. Dynamo splits
it at each ``backward()`` call and around each optimizer step (torch's own graph breaks), so it
runs as a few compiled graphs. ``cudagraphs=True`` (CUDA only) records the update, compiled or
not, once into a CUDA graph with :class:`tensordict.nn.CudaGraphModule` and replays it at every
later call, which removes the per-kernel launch cost. Both start after ``warmup`` eager updates;
the one-time cost of compiling / recording is measured (:attr:`SACUpdate.compile_seconds`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import CudaGraphModule
from torch import nn
from torch.optim import Adam, Optimizer
from torchrl.objectives import SoftUpdate

from ptsl_torchrl.objectives import MultiTaskSACLoss

__all__ = [
    "CUDAGRAPH_WARMUP",
    "ORDERS",
    "SACOptimizers",
    "SACUpdate",
    "make_sac_optimizers",
    "make_sac_update",
]

UpdateOrder = Literal["sequential", "joint"]
ORDERS: tuple[str, ...] = ("sequential", "joint")
#: Calls of the compiled (or eager) function that :class:`~tensordict.nn.CudaGraphModule` runs
#: on a side stream before it records the graph, at the next call: the compiler's first call and
#: its possible recompile are done by then.
CUDAGRAPH_WARMUP = 3
#: Adam's implementation flags: kept from the optimizer when a checkpoint's state is loaded.
_IMPLEMENTATION = ("fused", "foreach", "capturable")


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
        """Restores what :meth:`state_dict` returned.

        The implementation (fused, foreach, capturable) stays this optimizer's, not the saved
        one's: a run continued with ``compile`` or ``cudagraphs`` switched on or off keeps the
        optimizer those need, and the step counts move to the parameters' device where a fused
        or capturable Adam reads them.
        """
        for name, opt in self._asdict().items():
            if opt is None:
                continue
            flags = [{k: g[k] for k in _IMPLEMENTATION if k in g} for g in opt.param_groups]
            opt.load_state_dict(state_dict[name])
            for group, own in zip(opt.param_groups, flags, strict=True):
                group.update(own)
                if group.get("fused") or group.get("capturable"):
                    for param in group["params"]:
                        state = opt.state.get(param, {})
                        if torch.is_tensor(state.get("step")):
                            state["step"] = state["step"].to(param.device, torch.float32)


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
    compile: bool = False,
    capturable: bool = False,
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
            a floating-point tensor on a device that has the fused kernel (CPU, CUDA), and
            ``compile`` is false.
        compile: the steps will run inside ``torch.compile``: Adam's foreach implementation,
            which the compiler traces and fuses (it does not trace the fused kernel, which
            would run outside the compiled graphs).
        capturable: Adam keeps its step counts on the parameters' device and never reads them
            on the host, as a CUDA graph needs (``cudagraphs``).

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
        fused = not compile and all(_fusable(p) for params, _ in groups.values() for p in params)
    foreach = True if compile and not fused else None
    optimizers = {
        name: Adam(
            params, lr=lr, betas=betas, fused=bool(fused), foreach=foreach, capturable=capturable
        )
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
    cudagraphs: bool = False,
    warmup: int = 0,
) -> SACUpdate:
    """Builds ``update(batch) -> metrics``, one gradient step of everything.

    Args:
        loss: the multi-task SAC loss.
        optimizers: from :func:`make_sac_optimizers`.
        target_updater: the loss's :class:`~torchrl.objectives.SoftUpdate`.

    Keyword Args:
        order: ``"sequential"`` (paper's code: critic step, then actor loss with the new critic,
            then α) or ``"joint"`` (one backward of the summed losses).
        compile: wrap the whole update in ``torch.compile`` (worth it on a GPU; slower on small
            CPUs). Build the optimizers with ``make_sac_optimizers(..., compile=True)`` so that
            their steps are compiled too.
        compile_mode: ``mode`` passed to ``torch.compile``.
        cudagraphs: record the update (compiled or not) into a CUDA graph and replay it
            (:class:`tensordict.nn.CudaGraphModule`); needs CUDA parameters and optimizers built
            with ``capturable=True``. Every batch must then have the same shape and device. The
            recorded per-task layers run both of their paths and keep the right one
            (:func:`~ptsl_torchrl.modules.by_task_layout`).
        warmup: eager updates before the compiled / recorded function takes over (they also
            create the optimizers' state, so that the compiler sees it from its first call).

    Returns:
        A :class:`SACUpdate`: a callable taking a batch (batch size ``[B]``, keys of
        :class:`MultiTaskSACLoss`) and returning a detached tensordict of batch size ``[]``
        with the loss's output keys. It does not synchronise: reading a value (``.item()``)
        does.

    Raises:
        ValueError: unknown ``order``, negative ``warmup``, ``cudagraphs`` with parameters that
            are not on a CUDA device or optimizers that are not capturable.
    """
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}.")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"warmup must be a non-negative integer, got {warmup!r}.")
    device = next(iter(loss.parameters())).device
    if cudagraphs:
        if device.type != "cuda":
            raise ValueError(
                f"cudagraphs=True needs the loss's parameters on a CUDA device, not {device}."
            )
        groups = [g for opt in optimizers if opt is not None for g in opt.param_groups]
        if not all(group.get("capturable") for group in groups):
            raise ValueError(
                "cudagraphs=True needs capturable optimizers: "
                "make_sac_optimizers(..., capturable=True)."
            )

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
        loss_alpha = loss.reduced_alpha_loss(log_prob, task_id, batch)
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
    fast, ready_after = step, 0
    if compile:
        fast, ready_after = torch.compile(step, mode=compile_mode), 1
    if cudagraphs:
        fast = CudaGraphModule(fast, in_keys=[], out_keys=[], warmup=CUDAGRAPH_WARMUP)
        ready_after = CUDAGRAPH_WARMUP
    return SACUpdate(
        step, fast, warmup=warmup if ready_after else 0, ready_after=ready_after, device=device
    )


class SACUpdate:
    """``update(batch) -> metrics``: eager for ``warmup`` calls, then the fast function.

    Built by :func:`make_sac_update`.

    Args:
        eager: the update in eager mode.
        fast: the compiled and / or recorded update (``eager`` itself for an eager update).

    Keyword Args:
        warmup: calls of ``eager`` before ``fast`` takes over.
        ready_after: calls of ``fast`` until it runs at its steady speed (1 for a compiled
            function, :data:`CUDAGRAPH_WARMUP` for a CUDA graph, 0 when ``fast`` is ``eager``).
        device: the parameters' device, synchronised around the timed calls.

    Attributes:
        compile_seconds: wall time of the fast function's first ``ready_after`` calls (the
            compile, and for a CUDA graph its side-stream calls and the recording), device
            synchronised at both ends; ``None`` until they have run, and always ``None`` for an
            eager update.
        calls: updates done so far.
    """

    def __init__(
        self,
        eager: Callable[[TensorDictBase], TensorDictBase],
        fast: Callable[[TensorDictBase], TensorDictBase],
        *,
        warmup: int,
        ready_after: int,
        device: torch.device | None = None,
    ) -> None:
        self.eager, self.fast, self.device = eager, fast, device
        self.warmup, self.ready_after = warmup, ready_after
        self.compile_seconds: float | None = None
        self.calls = 0
        self._pending = 0.0

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        index = self.calls - self.warmup  # calls of the fast function before this one
        self.calls += 1
        if index < 0:
            return self.eager(batch)
        if index >= self.ready_after:
            return self.fast(batch)
        _synchronize(self.device)
        start = time.perf_counter()
        out = self.fast(batch)
        _synchronize(self.device)
        self._pending += time.perf_counter() - start
        if index == self.ready_after - 1:
            self.compile_seconds = self._pending
        return out


def _synchronize(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)
