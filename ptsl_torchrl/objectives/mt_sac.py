"""Multi-task SAC with one temperature per task ("disentangled alphas").

TorchRL's :class:`~torchrl.objectives.SACLoss` keeps one scalar ``log_alpha``. Multi-task SAC as
used by the PTSL paper (*Projected Task-Specific Layers for Multi-Task Reinforcement Learning*,
Somerville Roberts & Di, ICRA 2024, §II "Soft Actor-Critic", after Meta-World's MT-SAC) keeps one
``log_alpha`` per task and selects each sample's temperature by its task id, so that an easy task
whose policy collapses early cannot drag the entropy bonus of the hard ones with it.

:class:`MultiTaskSACLoss` takes every argument of ``SACLoss`` and, with ``num_tasks=1`` (the
default), computes what ``SACLoss`` computes (see ``docs/sacloss.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data.tensor_specs import Composite, TensorSpec
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss
from torchrl.objectives.sac import compute_rsample_log_prob

from ptsl_torchrl import keys

__all__ = ["MultiTaskSACLoss"]

AlphaLossForm = Literal["alpha", "log_alpha"]
_ALPHA_LOSS_FORMS: tuple[str, ...] = ("alpha", "log_alpha")
_REDUCTIONS: tuple[str, ...] = ("mean", "sum", "none")
_SCALAR_OUTPUT_MODES: tuple[str | None, ...] = (None, "exclude", "non_tensor")

# Entries added to SACLoss's output (``loss_actor``, ``loss_qvalue``, ``loss_alpha``, ``alpha``,
# ``entropy``).
ALPHA_PER_TASK = keys.ALPHA_PER_TASK
ENTROPY_PER_TASK = keys.ENTROPY_PER_TASK


class MultiTaskSACLoss(SACLoss):
    """SAC loss (v2: twin Q, no value network) with a temperature per task.

    ``log_alpha`` is a ``(T,)`` vector (a 0-d tensor, as in SACLoss, when ``T = 1``); every
    sample ``b`` of task ``j_b`` uses ``α_{j_b} = exp(log_alpha[j_b])`` in the three places where
    SAC uses α (the paper's code: facebookresearch/mtrl ``mtrl/agent/sac.py``, "disentangled
    alpha"):

    * Q target (no grad, α detached), computed by the loss's value estimator (TD(0) by default,
      see :meth:`make_value_estimator`)::

          y_b = r_b + γ (1 - terminated_b) (min_k Q'_k(s'_b, a'_b) - α_{j_b} log π(a'_b | s'_b))

    * actor loss (α and the critic parameters detached)::

          L_π = mean_b (α_{j_b} log π(a_b | s_b) - min_k Q_k(s_b, a_b))

    * temperature loss, in one of two forms (``alpha_loss_form``; ``sg`` = stop-gradient, H̄ = the
      target entropy)::

          "alpha" (default, the paper's code):  L_α = mean_b  α_j · sg(-log π(a_b | s_b) - H̄_j)
          "log_alpha" (TorchRL's SACLoss):      L_α = mean_b -log α_j · sg(log π(a_b | s_b) + H̄_j)

      with ``j = j_b``.

      Both push ``α_j`` down when task ``j``'s entropy is above its target ``H̄_j``; the
      reference form scales the step by ``α_j``. Only the entries of tasks present in the batch
      receive gradient.

    The task of a transition does not change between ``s`` and ``s'``, so the loss reads the task id
    once, from the root of the batch (``tensor_keys.task_id``), and uses it for all three terms.
    ``("next", task_id)`` must still be in the batch when the networks read the task id, because
    the target runs the actor and the target critics on ``batch["next"]``. With ``num_tasks=1``
    the task id is optional.

    A drop-in for ``SACLoss``: it takes every ``SACLoss`` argument with ``SACLoss``'s meaning, and
    with ``num_tasks=1`` and ``alpha_loss_form="log_alpha"`` its losses, ``td_error`` and
    gradients are ``SACLoss``'s (a ``SACLoss`` state dict loads into it). Two defaults differ, the
    paper's code's choices: ``loss_function="l2"`` (SACLoss: ``"smooth_l1"``) and
    ``alpha_loss_form="alpha"``. Give ``qvalue_network`` as ``make_qvalue_nets(qvalue)``: given
    one module, SACLoss re-draws the copies' parameters uniformly, which changes PTSL's ``N(0, 1)``
    initialisation.

    ``forward`` writes the detached ``td_error`` ``(*B,)`` (max over the Q networks of
    ``|Q_k(s, a) - y|``) into the batch under ``tensor_keys.priority``, as SACLoss does, so that
    ``PrioritizedReplayBuffer.update_tensordict_priority(batch)`` works; ``write_td_error=False``
    leaves the batch untouched. The networks run on shallow copies, so nothing else is written.

    Args:
        actor_network: stochastic actor (e.g. a :class:`~torchrl.modules.ProbabilisticActor` with a
            ``TanhNormal``) reading the observation (and, for task-conditioned models, the task id)
            and writing ``action`` with its log-probability.
        qvalue_network: Q(s, a) module writing ``state_action_value`` of shape ``(*B, 1)``. One
            module is copied ``num_qvalue_nets`` times (the copies are re-initialised by SACLoss);
            a list gives the copies explicitly.
        value_network: must be ``None`` (SAC v2, as in SACLoss when it is ``None``). SAC v1's
            state-value network is refused: its value loss and target would need the per-task α,
            which is not implemented (the paper's code is v2).

    Keyword Args:
        num_tasks: number of tasks ``T`` (≥ 1, default 1); task ids are integers in ``[0, T)``.
        num_qvalue_nets: as SACLoss: number of Q networks (2: twin Q).
        loss_function: as SACLoss, but **default** ``"l2"`` (the paper's MSE; SACLoss:
            ``"smooth_l1"``); also ``"l1"``, ``"smooth_l1"``. The Q loss is the sum over the Q
            networks of the batch reduction.
        alpha_init: as SACLoss: initial α, the same for every task.
        min_alpha: as SACLoss: lower clamp of every α (``None``: none).
        max_alpha: as SACLoss: upper clamp of every α (``None``: none).
        action_spec: as SACLoss: action spec used when ``target_entropy="auto"`` (default: the
            actor's spec). Give the *unbatched* spec: a spec of shape ``(T, A)`` is refused with
            ``T > 1`` (it would set ``-T·|A|``).
        fixed_alpha: as SACLoss: keep ``log_alpha`` fixed (a buffer) instead of learning it.
        target_entropy: ``"auto"`` (``-|A|`` for every task; resolved at construction when a spec
            is at hand, else on first use, as SACLoss), a float for every task, or a length-``T``
            sequence.
        delay_actor: as SACLoss: keep target actor parameters (SAC v2 does not use them).
        delay_qvalue: as SACLoss: keep target Q parameters (updated by a
            :class:`~torchrl.objectives.SoftUpdate`).
        delay_value: as SACLoss: accepted; without a value network it has no effect.
        gamma: as SACLoss: deprecated, any value but ``None`` raises ``TypeError`` (use
            :meth:`make_value_estimator`).
        priority_key: as SACLoss: deprecated, any value but ``None`` raises (use
            ``set_keys(priority=...)``).
        separate_losses: as SACLoss: parameters shared by actor and critic are trained only by
            the actor loss.
        reduction: as SACLoss: ``"mean"`` (default, also for ``None``), ``"sum"`` or ``"none"``
            (per-sample losses in a tensordict of the batch's batch size).
        skip_done_states: as SACLoss: the target's actor runs only on next states that are not
            done (terminated or truncated); their next action and log-probability are zero.
        deactivate_vmap: as SACLoss: run the Q networks in a loop instead of ``torch.vmap``.
        use_prioritized_weights: as SACLoss: ``"auto"``/``True`` weight every loss by the batch's
            ``priority_weight`` entry when present, ``False`` ignores it.
        scalar_output_mode: as SACLoss, with ``reduction="none"``: ``"exclude"`` (default, with
            SACLoss's warning when not given) drops ``alpha``, ``entropy`` and the per-task
            entries, ``"non_tensor"`` keeps them as non-tensor data.
        alpha_loss_form: ``"alpha"`` (default, the paper's code) or ``"log_alpha"`` (SACLoss's),
            see above.
        write_td_error: write ``td_error`` into the batch in ``forward`` (default ``True``, as
            SACLoss).

    Output (batch size ``[]``; the batch's with ``reduction="none"``):
        ``loss_actor``, ``loss_qvalue``, ``loss_alpha``: the losses;
        ``alpha``: mean over the ``T`` tasks of ``α_j`` (detached);
        ``entropy``: batch mean of ``-log π(a|s)`` (detached);
        ``alpha_per_task``: ``(T,)`` α of every task (detached);
        ``entropy_per_task``: ``(T,)`` mean of ``-log π(a|s)`` over the batch's samples of each
        task, **NaN for a task with no sample in the batch** (no data is not zero entropy).

    Raises:
        ValueError: ``value_network`` is not ``None``; an unknown ``alpha_loss_form``,
            ``reduction`` or ``scalar_output_mode``; ``num_tasks`` < 1; ``alpha_init`` ≤ 0; a
            ``target_entropy`` of the wrong length; an action spec batched over the tasks.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> backbone = TensorDictSequential(
        ...     TensorDictModule(MLP(5, 4, num_cells=[8]), ["observation"], ["params"]),
        ...     TensorDictModule(NormalParamExtractor(), ["params"], ["loc", "scale"]),
        ... )
        >>> actor = ProbabilisticActor(
        ...     backbone, in_keys=["loc", "scale"], spec=Bounded(-1.0, 1.0, shape=(2,)),
        ...     distribution_class=TanhNormal, return_log_prob=True,
        ... )
        >>> qvalue = ValueOperator(MLP(7, 1, num_cells=[8]), in_keys=["observation", "action"])
        >>> loss = MultiTaskSACLoss(actor, qvalue, num_tasks=3)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> task_id = torch.tensor([0, 0, 1, 1])
        >>> batch = TensorDict(
        ...     observation=torch.randn(4, 5), action=torch.rand(4, 2) * 2 - 1, task_id=task_id,
        ...     next=TensorDict(
        ...         observation=torch.randn(4, 5), task_id=task_id, reward=torch.randn(4, 1),
        ...         done=torch.zeros(4, 1, dtype=torch.bool),
        ...         terminated=torch.zeros(4, 1, dtype=torch.bool), batch_size=[4],
        ...     ),
        ...     batch_size=[4],
        ... )
        >>> out = loss(batch)
        >>> out["alpha_per_task"].shape, out["entropy_per_task"][2].isnan().item()
        (torch.Size([3]), True)
        >>> batch["td_error"].shape
        torch.Size([4])
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """Tensordict keys read by the loss, settable with ``set_keys(...)``.

        Attributes:
            task_id: integer task index of each sample, shape ``(*B,)`` or ``(*B, 1)``.
                Defaults to ``ptsl_torchrl.keys.TASK_ID``.
        """

        action: NestedKey = keys.ACTION
        state_action_value: NestedKey = keys.STATE_ACTION_VALUE
        reward: NestedKey = keys.REWARD
        done: NestedKey = keys.DONE
        terminated: NestedKey = keys.TERMINATED
        task_id: NestedKey = keys.TASK_ID

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        value_network: TensorDictModule | None = None,
        *,
        num_tasks: int = 1,
        num_qvalue_nets: int = 2,
        loss_function: str = "l2",
        alpha_init: float = 1.0,
        min_alpha: float | None = None,
        max_alpha: float | None = None,
        action_spec: TensorSpec | None = None,
        fixed_alpha: bool = False,
        target_entropy: Literal["auto"] | float | Sequence[float] = "auto",
        delay_actor: bool = False,
        delay_qvalue: bool = True,
        delay_value: bool = True,
        gamma: float | None = None,
        priority_key: str | None = None,
        separate_losses: bool = False,
        reduction: Literal["mean", "sum", "none"] | None = None,
        skip_done_states: bool = False,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
        scalar_output_mode: Literal["exclude", "non_tensor"] | None = None,
        alpha_loss_form: AlphaLossForm = "alpha",
        write_td_error: bool = True,
    ) -> None:
        # Validate everything before SACLoss copies and re-initialises the networks.
        if value_network is not None:
            raise ValueError(
                "MultiTaskSACLoss is SAC v2 (twin Q, no state-value network), as the paper's "
                "code; SAC v1's value_network would need the per-task α in its value loss and "
                "target, which is not implemented. Pass value_network=None."
            )
        if isinstance(num_tasks, bool) or not isinstance(num_tasks, int) or num_tasks < 1:
            raise ValueError(f"num_tasks must be an integer >= 1, got {num_tasks!r}.")
        if alpha_loss_form not in _ALPHA_LOSS_FORMS:
            raise ValueError(
                f"alpha_loss_form must be one of {_ALPHA_LOSS_FORMS}, got {alpha_loss_form!r}."
            )
        if reduction is not None and reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS} or None, got {reduction!r}.")
        if scalar_output_mode not in _SCALAR_OUTPUT_MODES:
            raise ValueError(
                f"scalar_output_mode must be one of {_SCALAR_OUTPUT_MODES}, "
                f"got {scalar_output_mode!r}."
            )
        if not alpha_init > 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init!r}.")
        per_task_entropy = _check_target_entropy(target_entropy, num_tasks)

        # Read by _set_in_keys, which SACLoss's __init__ already calls.
        self.num_tasks = num_tasks
        super().__init__(
            actor_network,
            qvalue_network,
            None,
            num_qvalue_nets=num_qvalue_nets,
            loss_function=loss_function,
            alpha_init=alpha_init,
            min_alpha=min_alpha,
            max_alpha=max_alpha,
            action_spec=action_spec,
            fixed_alpha=fixed_alpha,
            # One task: SACLoss's own scalar; several: "auto" stays lazy, the rest is set below.
            target_entropy=(
                target_entropy
                if per_task_entropy is None
                else float(per_task_entropy[0])
                if num_tasks == 1
                else 0.0
            ),
            delay_actor=delay_actor,
            delay_qvalue=delay_qvalue,
            delay_value=delay_value,
            gamma=gamma,
            priority_key=priority_key,
            separate_losses=separate_losses,
            reduction=reduction,
            skip_done_states=skip_done_states,
            deactivate_vmap=deactivate_vmap,
            use_prioritized_weights=use_prioritized_weights,
            scalar_output_mode=scalar_output_mode,
        )
        self.alpha_loss_form = alpha_loss_form
        self.write_td_error = bool(write_td_error)

        if num_tasks > 1:
            # SACLoss registered a 0-d log_alpha; replace it by one entry per task, keeping its
            # kind (Parameter when learned, buffer when fixed) so optimizers and state_dict see it
            # as usual.
            device = self.log_alpha.device
            log_alpha = torch.full((num_tasks,), math.log(alpha_init), device=device)
            self.log_alpha = log_alpha if fixed_alpha else nn.Parameter(log_alpha)
            if per_task_entropy is not None:
                delattr(self, "_target_entropy")
                self.register_buffer("_target_entropy", per_task_entropy.to(device))
        # SACLoss resolves "auto" lazily, on first use; resolve it now wherever that cannot fail
        # (a spec is at hand), so that the state_dict layout is fixed and no buffer is registered
        # inside a compiled update. A batched action spec is refused here already.
        if not isinstance(target_entropy, str) or self._auto_action_spec() is not None:
            self.target_entropy  # noqa: B018 (resolves the buffer)
        self.register_load_state_dict_pre_hook(_broadcast_scalar_alpha_state)

    # ------------------------------------------------------------------------------------------
    # target entropy
    def _auto_action_spec(self) -> TensorSpec | None:
        """The spec ``"auto"`` reads (``action_spec``, else the actor's, as SACLoss), or None."""
        spec = self._action_spec
        if spec is None:
            spec = getattr(self.actor_network, "spec", None)
        if isinstance(spec, Composite) and spec.get(self.tensor_keys.action, None) is None:
            return None  # e.g. an actor built without a spec: SACLoss fails on first use
        return spec

    def _check_action_spec(self) -> None:
        """Refuses an action spec batched over the tasks (``"auto"`` would count them too)."""
        spec = self._auto_action_spec()
        if spec is None or self.num_tasks == 1:
            return
        container_shape = torch.Size([])
        if isinstance(spec, Composite):
            container_shape = spec.shape
            spec = spec.get(self.tensor_keys.action, None)
            if spec is None or isinstance(spec, Composite):
                return
        shape = spec.shape[len(container_shape) :]
        if len(shape) > 1 and shape[0] == self.num_tasks:
            raise ValueError(
                f"The action spec has shape {tuple(shape)}: it is batched over the "
                f"{self.num_tasks} tasks, and target_entropy='auto' would be "
                f"{-shape.numel()} per task instead of {-shape[1:].numel()}. Give the unbatched "
                "spec (ptsl_torchrl.envs.action_spec_unbatched(env), "
                "env.full_action_spec_unbatched, or spec[0]) as the actor's spec or "
                "action_spec=, or an explicit target_entropy."
            )

    @property
    def target_entropy(self) -> Tensor:
        """Target entropy: 0-d for one task (as SACLoss), ``(T,)`` for ``T > 1``.

        ``"auto"`` is ``-|A|`` of the actor's (or ``action_spec``'s) unbatched action spec.
        """
        buffer = self._buffers.get("_target_entropy", None)
        if buffer is not None:
            return buffer
        if self._target_entropy == "auto":
            self._check_action_spec()
        value = SACLoss.target_entropy.fget(self)  # registers SACLoss's 0-d buffer
        if self.num_tasks > 1:
            self._buffers["_target_entropy"] = value.expand(self.num_tasks).clone()
        return self._buffers["_target_entropy"]

    # ------------------------------------------------------------------------------------------
    # keys
    def _set_in_keys(self) -> None:
        super()._set_in_keys()
        if self.num_tasks > 1:
            self._in_keys = sorted({*self._in_keys, self.tensor_keys.task_id}, key=str)

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            self._out_keys = [
                "loss_actor",
                "loss_qvalue",
                "loss_alpha",
                "alpha",
                "entropy",
                ALPHA_PER_TASK,
                ENTROPY_PER_TASK,
            ]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        self._out_keys = values

    def task_ids(self, tensordict: TensorDictBase) -> Tensor:
        """Reads the batch's task ids.

        Args:
            tensordict: batch of batch size ``*B``.

        Returns:
            int64 tensor of shape ``*B`` (zeros when ``num_tasks=1`` and the batch has none).

        Raises:
            KeyError: the batch has no task id (and ``num_tasks > 1``).
            ValueError: the entry is not integer or not of shape ``*B`` / ``(*B, 1)``.
        """
        task_id = tensordict.get(self.tensor_keys.task_id, default=None)
        batch_shape = tensordict.batch_size
        if task_id is None:
            if self.num_tasks == 1:
                return torch.zeros(batch_shape, dtype=torch.long, device=self.log_alpha.device)
            raise KeyError(
                f"The batch has no task id under {self.tensor_keys.task_id!r} (set another key "
                f"with loss.set_keys(task_id=...)); its keys are {list(tensordict.keys())}."
            )
        # Shape and dtype checks only: they are static, so they cost nothing under compile.
        if task_id.shape not in (batch_shape, (*batch_shape, 1)):
            raise ValueError(
                f"{self.tensor_keys.task_id!r} must have shape {tuple(batch_shape)} or "
                f"{(*batch_shape, 1)} (integer task indices), got {tuple(task_id.shape)}."
            )
        if task_id.dtype.is_floating_point or task_id.dtype.is_complex:
            raise ValueError(
                f"{self.tensor_keys.task_id!r} must hold integer task indices, got {task_id.dtype}."
            )
        return task_id.reshape(batch_shape).long()

    def _sample_alpha(self, tensordict: TensorDictBase) -> Tensor:
        """Detached α of every sample: ``(*B,)``, or SACLoss's 0-d α for one task."""
        alpha = self._alpha
        if alpha.ndim == 0:
            return alpha
        return alpha[self.task_ids(tensordict)]

    # ------------------------------------------------------------------------------------------
    # loss terms: the stock ones multiply by a scalar α; these gather α by task id.
    def _compute_target_v2(self, tensordict: TensorDictBase) -> Tensor:
        """Soft TD target with the per-task α (no grad).

        Args:
            tensordict: batch of batch size ``*B`` with its ``"next"`` entries.

        Returns:
            Target value of shape ``*B``.
        """
        alpha = self._sample_alpha(tensordict)  # () or (*B,)
        with torch.no_grad():
            # Shallow copies: the next action and the bootstrap value are written into these, not
            # into the caller's batch.
            next_td = tensordict.get(keys.NEXT).copy()
            with (
                set_exploration_type(ExplorationType.RANDOM),
                self.actor_network_params.to_module(
                    self.actor_network, preserve_module_state=False
                ),
            ):
                next_action, next_log_prob = self._next_action(next_td)  # (*B, A), (*B,)
            next_td.set(self.tensor_keys.action, next_action)
            next_q = self._vmap_qnetworkN0(next_td, self.target_qvalue_network_params).get(
                self.tensor_keys.state_action_value
            )  # (Q, *B, 1)
            soft = alpha * next_log_prob
            if next_q.shape[-soft.ndim :] != soft.shape:
                soft = soft.unsqueeze(-1)
            # Same operation order as SACLoss (subtract, then min over the Q copies), so that
            # equal alphas reproduce it bit for bit.
            next_value = (next_q - soft).min(0)[0]  # (*B, 1)
            next_td.set(self.value_estimator.tensor_keys.value, next_value)
            td = tensordict.copy()
            td.set(keys.NEXT, next_td)
            return self.value_estimator.value_estimate(td).squeeze(-1)

    def _next_action(self, next_td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Draws ``a' ~ π(·|s')``; with ``skip_done_states``, zeros where ``s'`` is done."""
        done = next_td.get(self.tensor_keys.done, default=None) if self.skip_done_states else None
        if done is None or not done.any():
            return compute_rsample_log_prob(self.actor_network.get_dist(next_td))
        keep = ~done.squeeze(-1)  # (*B,)
        action, log_prob = compute_rsample_log_prob(self.actor_network.get_dist(next_td[keep]))
        full_action = action.new_zeros((*keep.shape, *action.shape[1:]))
        full_action[keep] = action
        full_log_prob = log_prob.new_zeros((*keep.shape, *log_prob.shape[1:]))
        full_log_prob[keep] = log_prob
        return full_action, full_log_prob

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Actor loss ``mean(α_{j_b}·log π(a_b|s_b) − min_k Q_k(s_b, a_b))``, α detached.

        Args:
            tensordict: batch of batch size ``*B``.

        Returns:
            The reduced loss and ``{"log_prob": (*B,) detached log π(a|s)}``.
        """
        weights = self._maybe_get_priority_weight(tensordict)
        alpha = self._sample_alpha(tensordict)  # () or (*B,)
        # The actor writes its intermediate outputs (loc, scale, ...) into what it is given.
        actor_td = tensordict.select(*self.actor_network.in_keys, strict=False)
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            dist = self.actor_network.get_dist(actor_td)
            action, log_prob = compute_rsample_log_prob(dist)  # (*B, A), (*B,)
        q_td = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        q_td.set(self.tensor_keys.action, action)
        # Detached critic parameters: the actor loss must not train the critic.
        min_q = (
            self._vmap_qnetworkN0(q_td, self._cached_detached_qvalue_params)
            .get(self.tensor_keys.state_action_value)
            .min(0)[0]
            .squeeze(-1)
        )  # (*B,)
        if log_prob.shape != min_q.shape:
            raise RuntimeError(f"Losses shape mismatch: {log_prob.shape} and {min_q.shape}")
        loss = self._reduce_loss(alpha * log_prob - min_q, tensordict=tensordict, weights=weights)
        return loss, {"log_prob": log_prob.detach()}

    def alpha_loss(self, log_prob: Tensor, task_id: Tensor | None = None) -> Tensor:
        """Per-sample temperature loss (not reduced), in the form set by ``alpha_loss_form``.

        Args:
            log_prob: log π(a|s) of fresh actions, shape ``*B`` (detached here in any case).
            task_id: int64 task index of each sample, shape ``*B``; optional when
                ``num_tasks=1`` (as SACLoss's ``alpha_loss(log_prob)``).

        Returns:
            Loss of shape ``*B``; its gradient reaches only ``log_alpha[task_id]``.
        """
        log_alpha, target_entropy = self.log_alpha, self.target_entropy
        if log_alpha.ndim:
            if task_id is None:
                raise ValueError(f"alpha_loss needs the task ids with num_tasks={self.num_tasks}.")
            log_alpha, target_entropy = log_alpha[task_id], target_entropy[task_id]  # (*B,)
        gap = log_prob.detach() + target_entropy  # log π + H̄ = -(entropy - H̄)
        if self.alpha_loss_form == "alpha":
            return log_alpha.exp() * -gap
        return -log_alpha * gap

    def _alpha_loss(self, log_prob: Tensor, task_id: Tensor | None = None) -> Tensor:
        return self.alpha_loss(log_prob, task_id)

    def reduced_alpha_loss(
        self, log_prob: Tensor, task_id: Tensor | None, tensordict: TensorDictBase
    ) -> Tensor:
        """Temperature loss reduced as the actor and Q losses are.

        The loss's ``reduction``, each sample weighted by the batch's ``priority_weight`` entry
        (as set by ``use_prioritized_weights``): what :meth:`forward` returns as
        ``loss_alpha``, for updates that step the three losses one after the other.

        Args:
            log_prob: log π(a|s) of fresh actions, shape ``*B``.
            task_id: int64 task index of each sample, shape ``*B`` (see :meth:`alpha_loss`).
            tensordict: the batch the log-probabilities come from.

        Returns:
            The reduced loss (shape ``*B`` with ``reduction="none"``).
        """
        return self._reduce_loss(
            self.alpha_loss(log_prob, task_id),
            tensordict=tensordict,
            weights=self._maybe_get_priority_weight(tensordict),
        )

    def task_statistics(self, log_prob: Tensor, task_id: Tensor) -> dict[str, Tensor]:
        """Detached α and entropy summaries, overall and per task.

        Args:
            log_prob: log π(a|s), shape ``*B``.
            task_id: int64 task index of each sample, shape ``*B``.

        Returns:
            ``alpha`` (mean over tasks; SACLoss's α for one task), ``entropy`` (batch mean),
            ``alpha_per_task`` ``(T,)`` and ``entropy_per_task`` ``(T,)`` (NaN where the batch
            has no sample of the task).
        """
        entropy = -log_prob.detach()
        flat_entropy, task_id = entropy.reshape(-1), task_id.reshape(-1)  # (N,)
        alpha = self._alpha  # () or (T,)
        # Sum and count per task by index_add (no data-dependent shapes); 0 / 0 gives the NaN.
        zeros = flat_entropy.new_zeros(self.num_tasks)
        total = zeros.index_add(0, task_id, flat_entropy)
        count = zeros.index_add(0, task_id, torch.ones_like(flat_entropy))
        return {
            "alpha": alpha.mean() if alpha.ndim else alpha,
            "entropy": entropy.mean(),
            ALPHA_PER_TASK: alpha.reshape(self.num_tasks),
            ENTROPY_PER_TASK: total / count,
        }

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the three SAC losses with per-task α.

        Writes ``td_error`` into ``tensordict`` (unless ``write_td_error=False``).

        Args:
            tensordict: batch of batch size ``*B`` (see the class docstring for its keys).

        Returns:
            A tensordict of batch size ``[]`` (``*B`` with ``reduction="none"``) with the keys
            listed in :attr:`out_keys` (the scalar ones only as SACLoss keeps them).
        """
        task_id = self.task_ids(tensordict)
        # Same order as SACLoss (critic, then actor), so both draw the same random actions.
        loss_qvalue, value_metadata = self.qvalue_v2_loss(tensordict)
        loss_actor, actor_metadata = self.actor_loss(tensordict)
        log_prob = actor_metadata["log_prob"]
        loss_alpha = self.reduced_alpha_loss(log_prob, task_id, tensordict)
        if self.write_td_error:
            tensordict.set(self.tensor_keys.priority, value_metadata["td_error"])
        if loss_actor.shape != loss_qvalue.shape:
            raise RuntimeError(f"Losses shape mismatch: {loss_actor.shape} and {loss_qvalue.shape}")
        losses = {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha}
        statistics = self.task_statistics(log_prob, task_id)
        if self.reduction == "none":
            out = TensorDict(losses, batch_size=tensordict.batch_size)
            if self.scalar_output_mode == "non_tensor":
                for key, value in statistics.items():
                    out.set_non_tensor(key, value)
        else:
            out = TensorDict({**losses, **statistics}, batch_size=[])
        self._clear_weakrefs(
            tensordict,
            out,
            "actor_network_params",
            "qvalue_network_params",
            "target_actor_network_params",
            "target_qvalue_network_params",
        )
        return out


def _broadcast_scalar_alpha_state(
    module: MultiTaskSACLoss, state_dict: dict[str, Any], prefix: str, *args: Any
) -> None:
    """``load_state_dict`` pre-hook: fits a one-element ``log_alpha``/``_target_entropy``.

    A SACLoss state dict (0-d entries) then loads for any ``T`` (broadcast to every task), and a
    ``(1,)`` entry into a one-task loss's 0-d one.
    """
    for name in ("log_alpha", "_target_entropy"):
        key = prefix + name
        value = state_dict.get(key)
        own = getattr(module, name, None)
        if not isinstance(value, Tensor) or own is None or value.shape == own.shape:
            continue
        if value.numel() == 1:
            state_dict[key] = value.reshape(()).expand(own.shape).clone()


def _check_target_entropy(
    target_entropy: Literal["auto"] | float | Sequence[float], num_tasks: int
) -> Tensor | None:
    """Validates ``target_entropy``; returns the ``(T,)`` values, or ``None`` for ``"auto"``."""
    if isinstance(target_entropy, str):
        if target_entropy != "auto":
            raise ValueError(
                "target_entropy must be 'auto', a float or a sequence of num_tasks floats, "
                f"got {target_entropy!r}."
            )
        return None
    try:
        values = torch.as_tensor(target_entropy, dtype=torch.get_default_dtype())
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(
            "target_entropy must be 'auto', a float or a sequence of num_tasks floats, "
            f"got {target_entropy!r}."
        ) from err
    if values.ndim == 0:
        return values.expand(num_tasks).clone()
    if values.shape != (num_tasks,):
        raise ValueError(
            f"target_entropy must have one entry per task ({num_tasks}), got shape "
            f"{tuple(values.shape)}."
        )
    return values.clone()
