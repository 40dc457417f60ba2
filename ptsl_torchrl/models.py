"""Actor and critic factories: every architecture as a TorchRL policy and Q network, by key.

The networks are plain tensor modules (``ptsl_torchrl.modules``); this file is where the
TensorDict contract lives. :func:`make_actor_critic` returns

* a :class:`~torchrl.modules.ProbabilisticActor` reading ``observation`` and ``task_id`` and
  writing ``loc``/``scale``, the action and its log-probability; the action follows a
  ``TanhNormal`` whose log-std is squashed into ``[-20, 2]`` as in the authors' code
  (``log_std = lo + ½(hi - lo)(tanh(raw) + 1)``); deterministic mode gives
  ``tanh(loc)``;
* a :class:`~torchrl.modules.ValueOperator` reading ``observation``, ``action`` and ``task_id``
  and writing ``state_action_value`` ``(*B, 1)``.

Architectures (``arch``), each built by a keyword-only ``make_<arch>_networks`` whose keyword
arguments are the ``arch_kwargs`` (and the keys of the Hydra ``configs/model/<arch>.yaml``); the
actor and each Q network have their own copy of everything:

* ``mtsac`` (:func:`make_mtsac_networks`): a shared MLP on the state, no task input (optionally
  a one-hot task id);
* ``mtmhsac`` (:func:`make_mtmhsac_networks`): a shared MLP trunk, one output head per task;
* ``softmod`` (:func:`make_softmod_networks`): Soft Modularization as the authors' code runs it;
* ``care`` (:func:`make_care_networks`): the CARE encoder, then a shared MLP;
* ``care_ptsl`` (:func:`make_care_ptsl_networks`): the CARE encoder, then a PTSL backbone;
* ``ptsl`` (:func:`make_ptsl_networks`): a PTSL backbone on the raw state.

All but ``softmod`` are an encoder (none, one-hot, CARE) times a trunk (shared MLP, PTSL,
multi-head MLP), built by :func:`make_encoder_trunk_networks`; ``make_<arch>_networks`` only
names the pair and passes its options on.

Where this differs from the authors' code (and why): there, the actor's and the critic's
CARE experts are one tied tensor trained by the critic loss only, the actor's attention network
is never trained, one task encoder is shared by actor and critic, and the twin Q networks share
one encoder. TorchRL's ``SACLoss`` gives the actor and each stacked Q network their own
parameters, so here every network owns its encoder and task encoder and trains them with its
own loss (the CARE modules' ``detach_*`` options reproduce the authors' detaching where wanted).
:func:`ptsl_torchrl.params.count_parameters` reports the paper's count (encoder counted once per
critic, as the authors' code has it) next to the plain count of what is instantiated.

Twin critics: TorchRL's ``SACLoss`` copies a single Q module ``num_qvalue_nets`` times and, for
a module it is given once, *resamples every parameter uniformly between its min and max*. That
leaves zero tensors zero but turns PTSL's ``N(0, 1)`` task weights (and Soft Modularization's
embedding table) into a wider uniform. Pass ``make_qvalue_nets(qvalue)`` instead: independent
copies, each initialised as the authors' code initialises its networks (:func:`init_weights_`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import torch
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from ptsl_torchrl.keys import ACTION, LOC, OBSERVATION, SCALE, STATE_ACTION_VALUE, TASK_ID
from ptsl_torchrl.modules.care import CAREEncoder
from ptsl_torchrl.modules.heads import MultiHeadMLP
from ptsl_torchrl.modules.layers import BatchedLinear
from ptsl_torchrl.modules.mlp import SharedMLP, TaskOneHot
from ptsl_torchrl.modules.ptsl import PTSLBackbone, Residual, TaskLinear
from ptsl_torchrl.modules.softmod import SoftModActor, SoftModQNet
from ptsl_torchrl.modules.task_embeddings import load_task_embeddings

__all__ = [
    "ARCHS",
    "ActorNetwork",
    "QNetwork",
    "TanhLogStdNormalParams",
    "init_weights_",
    "make_actor_critic",
    "make_actor_critic_from_env",
    "make_care_networks",
    "make_care_ptsl_networks",
    "make_encoder_trunk_networks",
    "make_mtmhsac_networks",
    "make_mtsac_networks",
    "make_networks",
    "make_ptsl_networks",
    "make_qvalue_nets",
    "make_softmod_networks",
]

#: Log-std bounds of the authors' code (``metaworld_actor.yaml``).
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


# ============================================================================================
# Pure networks
# ============================================================================================


class ActorNetwork(nn.Module):
    """``trunk(encoder(s, j), j)``: the policy trunk of every architecture but Soft-Mod.

    Args:
        encoder: ``(observation (*B, I), task_id (*B,)) -> (*B, F)``, or ``None`` for the raw
            state (``F = I``). The per-copy observation encoder (CARE's mixture, a one-hot
            append); its ``task_encoder`` submodule, if any, is the language/task encoder.
        trunk: ``(x (*B, F), task_id (*B,)) -> (*B, 2 |A|)``.

    Shapes:
        ``forward(observation (*B, I), task_id (*B,)) -> (*B, 2 |A|)`` (loc and raw log-std).
    """

    def __init__(self, encoder: nn.Module | None, trunk: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.trunk = trunk

    def forward(self, observation: Tensor, task_id: Tensor) -> Tensor:
        """Policy parameters ``(*B, 2 |A|)`` of each row."""
        if self.encoder is None:
            return self.trunk(observation, task_id)
        return self.trunk(self.encoder(observation, task_id), task_id)


class QNetwork(nn.Module):
    """``trunk([encoder(s, j) ; a], j)``: the Q network of every architecture but Soft-Mod.

    Args:
        encoder: as for :class:`ActorNetwork`.
        trunk: ``(x (*B, F + |A|), task_id (*B,)) -> (*B, 1)``.

    Shapes:
        ``forward(observation (*B, I), action (*B, A), task_id (*B,)) -> (*B, 1)``.
    """

    def __init__(self, encoder: nn.Module | None, trunk: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.trunk = trunk

    def forward(self, observation: Tensor, action: Tensor, task_id: Tensor) -> Tensor:
        """Q value ``(*B, 1)`` of each row."""
        if self.encoder is None:
            return self.trunk(torch.cat([observation, action], dim=-1), task_id)
        x = self.encoder(observation, task_id)
        return self.trunk(torch.cat([x, action], dim=-1), task_id)


class TanhLogStdNormalParams(nn.Module):
    """Split an actor network's output into ``loc`` and ``scale``.

    ``log_std = lo + ½(hi - lo)(tanh(raw) + 1)`` maps the raw half into ``[lo, hi]`` smoothly
    (the authors' choice, rather than clamping or softplus); ``scale = exp(log_std)``.

    Args:
        net: ``(observation, task_id) -> (*B, 2 |A|)``.
        log_std_min: ``lo``.
        log_std_max: ``hi``.

    Shapes:
        ``forward(observation, task_id) -> (loc (*B, A), scale (*B, A))``.
    """

    def __init__(
        self, net: nn.Module, log_std_min: float = LOG_STD_MIN, log_std_max: float = LOG_STD_MAX
    ) -> None:
        super().__init__()
        if not log_std_max > log_std_min:
            raise ValueError(
                f"log_std_max must exceed log_std_min, got [{log_std_min}, {log_std_max}]"
            )
        self.net = net
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)

    def forward(self, observation: Tensor, task_id: Tensor) -> tuple[Tensor, Tensor]:
        """``(loc, scale)`` of each row."""
        loc, raw = self.net(observation, task_id).chunk(2, dim=-1)
        half_range = 0.5 * (self.log_std_max - self.log_std_min)
        log_std = self.log_std_min + half_range * (torch.tanh(raw) + 1.0)
        return loc, log_std.exp()

    def extra_repr(self) -> str:
        return f"log_std_bounds=[{self.log_std_min}, {self.log_std_max}]"


# ============================================================================================
# Per-architecture builders (keyword-only: a mistyped arch kwarg is a TypeError naming it)
# ============================================================================================


#: Observation encoders of :func:`make_encoder_trunk_networks`: the raw state, the state with a
#: one-hot task id appended, or CARE's mixture of experts (:class:`CAREEncoder`).
Encoder = Literal["none", "one_hot", "care"]
#: Trunks: a shared MLP, a PTSL backbone, or a shared MLP with one output head per task.
Trunk = Literal["mlp", "ptsl", "multi_head"]
_TRUNKS: dict[str, Callable[..., nn.Module]] = {
    "mlp": SharedMLP,
    "ptsl": PTSLBackbone,
    "multi_head": MultiHeadMLP,
}


def _care_encoder(
    *,
    observation_dim: int,
    task_names: Sequence[str] | None,
    num_tasks: int,
    task_embeddings_path: str | None = None,
    num_experts: int,
    encoder_hidden_dim: int,
    feature_dim: int,
    task_encoding_dim: int,
    detach_task_encoding_in_attention: bool,
) -> CAREEncoder:
    if task_names is None:
        raise ValueError(
            "CARE architectures embed each task's description: pass task_names (the tasks in "
            "task-id order, e.g. metaworld_task_names('MT10'))"
        )
    if len(task_names) != num_tasks:
        raise ValueError(f"got {len(task_names)} task_names for num_tasks={num_tasks}")
    return CAREEncoder(
        obs_dim=observation_dim,
        task_embeddings=load_task_embeddings(task_names, task_embeddings_path),
        num_experts=num_experts,
        hidden_dim=encoder_hidden_dim,
        feature_dim=feature_dim,
        task_encoding_dim=task_encoding_dim,
        detach_task_encoding_in_attention=detach_task_encoding_in_attention,
    )


def make_encoder_trunk_networks(
    *,
    encoder: Encoder,
    trunk: Trunk,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    encoder_kwargs: Mapping[str, object] | None = None,
    trunk_kwargs: Mapping[str, object] | None = None,
) -> tuple[ActorNetwork, QNetwork]:
    """An actor and a Q network, each ``trunk(encoder(s, j), j)`` with its own copy of both.

    Every architecture but Soft Modularization is one of these (``make_<arch>_networks``).

    Keyword Args:
        encoder: ``"none"`` (the raw state), ``"one_hot"`` (a one-hot task id appended) or
            ``"care"`` (:class:`CAREEncoder`, built from ``encoder_kwargs``: the keyword
            arguments of CARE in :func:`make_care_networks`).
        trunk: ``"mlp"`` (:class:`SharedMLP`), ``"ptsl"`` (:class:`PTSLBackbone`) or
            ``"multi_head"`` (:class:`MultiHeadMLP`), built from ``trunk_kwargs`` with the
            input and output sizes (and, but for ``"mlp"``, ``num_tasks``) filled in: the
            actor's trunk maps the encoding to ``2 |A|``, the Q network's ``[encoding ; a]``
            to 1.
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: the tasks in task-id order (CARE needs them).
        encoder_kwargs: options of the encoder (CARE only).
        trunk_kwargs: options of the trunk, e.g. ``hidden_dim``, ``num_layers``.

    Returns:
        ``(actor_net, q_net)``.
    """
    if trunk not in _TRUNKS:
        raise ValueError(f"trunk must be one of {sorted(_TRUNKS)}, got {trunk!r}")
    if encoder == "care":
        encoders: list[nn.Module | None] = [
            _care_encoder(
                observation_dim=observation_dim,
                task_names=task_names,
                num_tasks=num_tasks,
                **(encoder_kwargs or {}),
            )
            for _ in range(2)
        ]
        features = encoders[0].out_features
    elif encoder == "one_hot":
        encoders = [TaskOneHot(num_tasks), TaskOneHot(num_tasks)]
        features = observation_dim + num_tasks
    elif encoder == "none":
        encoders = [None, None]
        features = observation_dim
    else:
        raise ValueError(f"encoder must be one of ['care', 'none', 'one_hot'], got {encoder!r}")
    kwargs = dict(trunk_kwargs or {})
    if trunk != "mlp":
        kwargs["num_tasks"] = num_tasks
    make_trunk = _TRUNKS[trunk]
    actor = ActorNetwork(encoders[0], make_trunk(in_dim=features, out_dim=2 * action_dim, **kwargs))
    q = QNetwork(encoders[1], make_trunk(in_dim=features + action_dim, out_dim=1, **kwargs))
    return actor, q


# ============================================================================================
# Per-architecture builders (keyword-only: a mistyped arch kwarg is a TypeError naming it)
# ============================================================================================


def make_mtsac_networks(
    *,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    hidden_dim: int = 400,
    num_layers: int = 3,
    one_hot_task_id: bool = False,
) -> tuple[ActorNetwork, QNetwork]:
    """MT-SAC: a shared MLP whose only per-task part is the temperature.

    Keyword Args:
        num_tasks: ``T``.
        observation_dim: state size ``I``.
        action_dim: ``|A|``.
        task_names: unused (accepted so that every builder has the same runtime arguments).
        hidden_dim: ``H`` (paper: 400).
        num_layers: ``N`` hidden layers (paper: 3).
        one_hot_task_id: append a one-hot task id to the state (the paper's MT-SAC does
            not: the task id never enters its networks).

    Returns:
        ``(actor_net, q_net)``.
    """
    return make_encoder_trunk_networks(
        encoder="one_hot" if one_hot_task_id else "none",
        trunk="mlp",
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        trunk_kwargs={"hidden_dim": hidden_dim, "num_layers": num_layers},
    )


def make_mtmhsac_networks(
    *,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    hidden_dim: int = 400,
    num_layers: int = 3,
    task_layers: int = 1,
) -> tuple[ActorNetwork, QNetwork]:
    """MT-MH-SAC: a shared MLP trunk with per-task last layers.

    Keyword Args:
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: unused.
        hidden_dim: width of the shared hidden layers.
        num_layers: number of shared hidden layers.
        task_layers: per-task layers, the output head included: 1 (Meta-World+'s MT-MH-SAC:
            one output layer per task) or 2 (mtrl's multi-head SAC: a per-task ``H -> H``
            layer, then the head; mtrl's shared trunk has ``num_layers=4``).

    Returns:
        ``(actor_net, q_net)``.
    """
    return make_encoder_trunk_networks(
        encoder="none",
        trunk="multi_head",
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        trunk_kwargs={
            "hidden_dim": hidden_dim,
            "num_layers": num_layers,
            "task_layers": task_layers,
        },
    )


def make_softmod_networks(
    *,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    hidden_dim: int = 326,
    num_modules: int = 4,
    encoder_hidden_dim: int = 50,
    feature_dim: int = 50,
    task_encoding_dim: int = 50,
) -> tuple[SoftModActor, SoftModQNet]:
    """Soft Modularization as the authors' code runs it: 2 module layers, 1 routing step.

    Keyword Args:
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: unused (the task encoding is a learned embedding table).
        hidden_dim: module width ``H`` (authors' code: 326; the paper's text says 400).
        num_modules: modules per layer ``E``.
        encoder_hidden_dim: hidden width of the state encoder MLP.
        feature_dim: state-encoding size.
        task_encoding_dim: task-encoding size (must equal ``feature_dim``).

    Returns:
        ``(actor_net, q_net)``.
    """
    kwargs = {
        "obs_dim": observation_dim,
        "num_tasks": num_tasks,
        "action_dim": action_dim,
        "hidden_dim": hidden_dim,
        "num_modules": num_modules,
        "encoder_hidden": encoder_hidden_dim,
        "feature_dim": feature_dim,
        "task_encoding_dim": task_encoding_dim,
    }
    return SoftModActor(**kwargs), SoftModQNet(**kwargs)


def make_care_networks(
    *,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    hidden_dim: int = 400,
    num_layers: int = 3,
    num_experts: int = 4,
    encoder_hidden_dim: int = 50,
    feature_dim: int = 50,
    task_encoding_dim: int = 50,
    detach_task_encoding_in_attention: bool = False,
    task_embeddings_path: str | None = None,
) -> tuple[ActorNetwork, QNetwork]:
    """CARE: mixture-of-experts encoder with task attention, then a shared MLP.

    Keyword Args:
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: the tasks in task-id order (required: their descriptions' embeddings
            drive the attention).
        hidden_dim: trunk width ``H`` (paper: 400).
        num_layers: trunk hidden layers ``N`` (paper: 3).
        num_experts: ``K`` (paper: 4).
        encoder_hidden_dim: hidden width of the experts and the attention network (50).
        feature_dim: expert output size (50).
        task_encoding_dim: task-encoding size (50); the trunk reads ``feature_dim +
            task_encoding_dim`` features (``+ |A|`` for Q).
        detach_task_encoding_in_attention: the attention reads the task encoding detached
            (what the authors' code intended; its misspelled config key left it off).
        task_embeddings_path: a JSON file ``task name -> vector`` instead of the packaged
            all-MiniLM-L6-v2 vectors.

    Returns:
        ``(actor_net, q_net)``.
    """
    return make_encoder_trunk_networks(
        encoder="care",
        trunk="mlp",
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        task_names=task_names,
        encoder_kwargs={
            "num_experts": num_experts,
            "encoder_hidden_dim": encoder_hidden_dim,
            "feature_dim": feature_dim,
            "task_encoding_dim": task_encoding_dim,
            "detach_task_encoding_in_attention": detach_task_encoding_in_attention,
            "task_embeddings_path": task_embeddings_path,
        },
        trunk_kwargs={"hidden_dim": hidden_dim, "num_layers": num_layers},
    )


def make_care_ptsl_networks(
    *,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    hidden_dim: int = 326,
    num_layers: int = 3,
    ptsl_dim: int = 50,
    shared_projection: bool = True,
    residual: Residual = "none",
    residual_previous_projection: bool = True,
    num_experts: int = 4,
    encoder_hidden_dim: int = 50,
    feature_dim: int = 50,
    task_encoding_dim: int = 50,
    detach_task_encoding_in_attention: bool = False,
    task_embeddings_path: str | None = None,
) -> tuple[ActorNetwork, QNetwork]:
    """CARE + PTSL: the CARE encoder, then a PTSL backbone selected by task id.

    Keyword Args:
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: the tasks in task-id order (required, as for CARE).
        hidden_dim: ``H`` (paper: 326 on MT10, 274 on MT50; 400 for the shallow variant).
        num_layers: ``N`` hidden layers (paper: 3; shallow: 2).
        ptsl_dim: ``D`` (paper: 50 on MT10, 32 on MT50).
        shared_projection: one ``P*_down``/``P*_up`` per network (paper's main results) or
            independent projections per layer (ablation).
        residual: ``"none"``, ``"sum"``, ``"learnable_sum"`` or ``"learnable_projection"``
            (paper §III-C.3).
        residual_previous_projection: residuals also mix the previous layer's projected input,
            as the authors' code does; ``False`` gives the paper's two-term ``g``.
        num_experts, encoder_hidden_dim, feature_dim, task_encoding_dim,
        detach_task_encoding_in_attention, task_embeddings_path: the CARE encoder's options,
            as in :func:`make_care_networks`.

    Returns:
        ``(actor_net, q_net)``.
    """
    return make_encoder_trunk_networks(
        encoder="care",
        trunk="ptsl",
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        task_names=task_names,
        encoder_kwargs={
            "num_experts": num_experts,
            "encoder_hidden_dim": encoder_hidden_dim,
            "feature_dim": feature_dim,
            "task_encoding_dim": task_encoding_dim,
            "detach_task_encoding_in_attention": detach_task_encoding_in_attention,
            "task_embeddings_path": task_embeddings_path,
        },
        trunk_kwargs={
            "hidden_dim": hidden_dim,
            "num_layers": num_layers,
            "ptsl_dim": ptsl_dim,
            "shared_projection": shared_projection,
            "residual": residual,
            "residual_previous_projection": residual_previous_projection,
        },
    )


def make_ptsl_networks(
    *,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    hidden_dim: int = 367,
    num_layers: int = 3,
    ptsl_dim: int = 50,
    shared_projection: bool = True,
    residual: Residual = "none",
    residual_previous_projection: bool = True,
) -> tuple[ActorNetwork, QNetwork]:
    """PTSL only: a PTSL backbone on the raw state; the task id enters only there.

    Keyword Args:
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: unused.
        hidden_dim: ``H`` (paper: 367 on MT10, 325 on MT50).
        num_layers: ``N`` (paper: 3).
        ptsl_dim: ``D`` (paper: 50 on MT10, 32 on MT50).
        shared_projection: as in :func:`make_care_ptsl_networks`.
        residual: as in :func:`make_care_ptsl_networks`. With the raw 12-d state the first
            layer has no down projection, so the three-term residuals are not available
            (``residual_previous_projection=False`` is).
        residual_previous_projection: as in :func:`make_care_ptsl_networks`.

    Returns:
        ``(actor_net, q_net)``.
    """
    return make_encoder_trunk_networks(
        encoder="none",
        trunk="ptsl",
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        trunk_kwargs={
            "hidden_dim": hidden_dim,
            "num_layers": num_layers,
            "ptsl_dim": ptsl_dim,
            "shared_projection": shared_projection,
            "residual": residual,
            "residual_previous_projection": residual_previous_projection,
        },
    )


#: ``arch`` name -> builder of ``(actor_net, q_net)``.
ARCHS: dict[str, Callable[..., tuple[nn.Module, nn.Module]]] = {
    "mtsac": make_mtsac_networks,
    "mtmhsac": make_mtmhsac_networks,
    "softmod": make_softmod_networks,
    "care": make_care_networks,
    "care_ptsl": make_care_ptsl_networks,
    "ptsl": make_ptsl_networks,
}


def make_networks(
    *,
    arch: str,
    num_tasks: int,
    observation_dim: int,
    action_dim: int,
    task_names: Sequence[str] | None = None,
    **arch_kwargs: object,
) -> tuple[nn.Module, nn.Module]:
    """The pure ``(actor_net, q_net)`` modules of an architecture (no TensorDict wrapping).

    Keyword Args:
        arch: one of :data:`ARCHS`.
        num_tasks: ``T``.
        observation_dim: state size.
        action_dim: ``|A|``.
        task_names: tasks in task-id order (CARE architectures need them).
        **arch_kwargs: the builder's own keyword arguments (see ``make_<arch>_networks``).

    Returns:
        ``actor_net(observation, task_id) -> (*B, 2A)``, ``q_net(observation, action, task_id)
        -> (*B, 1)``.

    Raises:
        ValueError: unknown ``arch``.
        TypeError: an ``arch_kwargs`` key the builder does not take.
    """
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {sorted(ARCHS)}, got {arch!r}")
    return ARCHS[arch](
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        task_names=task_names,
        **arch_kwargs,
    )


# ============================================================================================
# TensorDict wrapping
# ============================================================================================


def _action_bound(bound: Tensor) -> float | Tensor:
    # A scalar bound keeps no tensor on the distribution kwargs (so nothing to move between
    # devices); per-dimension bounds are kept as given.
    flat = bound.reshape(-1)
    return float(flat[0]) if bool((flat == flat[0]).all()) else bound.clone()


def make_actor_critic(
    *,
    arch: str,
    num_tasks: int,
    observation_dim: int,
    action_spec: TensorSpec,
    task_names: Sequence[str] | None = None,
    observation_key: NestedKey = OBSERVATION,
    task_id_key: NestedKey = TASK_ID,
    action_key: NestedKey = ACTION,
    **arch_kwargs: object,
) -> tuple[ProbabilisticActor, ValueOperator]:
    """Build an architecture's actor and Q network as TorchRL modules.

    Keyword Args:
        arch: ``"mtsac"``, ``"mtmhsac"``, ``"softmod"``, ``"care"``, ``"care_ptsl"`` or
            ``"ptsl"``.
        num_tasks: ``T``.
        observation_dim: size of ``observation`` (12 for the paper's Meta-World v1 state, 39
            for v3).
        action_spec: the env's *unbatched* action spec, a ``Bounded`` of shape ``(A,)``.
        task_names: tasks in task-id order (required by ``care`` and ``care_ptsl``).
        observation_key: key of the observation.
        task_id_key: key of the integer task id.
        action_key: key of the action.
        **arch_kwargs: the keyword arguments of ``make_<arch>_networks`` (documented there).

    Returns:
        ``(actor, qvalue)``. For ``SACLoss`` twin critics pass ``make_qvalue_nets(qvalue)``
        (see the module docstring for why).

    Raises:
        ValueError: unknown ``arch``, or an action spec that is not an unbatched ``Bounded``.
        TypeError: an ``arch_kwargs`` key the builder does not take.

    Examples:
        >>> from torchrl.data import Bounded
        >>> actor, qvalue = make_actor_critic(
        ...     arch="mtsac", num_tasks=10, observation_dim=39,
        ...     action_spec=Bounded(-1.0, 1.0, shape=(4,)))
        >>> actor.in_keys
        ['observation', 'task_id']
    """
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"action_spec must be a torchrl.data.Bounded spec, got {type(action_spec).__name__}"
        )
    if len(action_spec.shape) != 1:
        raise ValueError(
            "action_spec must be the unbatched action spec of shape (A,), got shape "
            f"{tuple(action_spec.shape)} (pass env.action_spec_unbatched or spec[0])"
        )
    action_dim = action_spec.shape[-1]
    actor_net, q_net = make_networks(
        arch=arch,
        num_tasks=num_tasks,
        observation_dim=observation_dim,
        action_dim=action_dim,
        task_names=task_names,
        **arch_kwargs,
    )
    params = TensorDictModule(
        TanhLogStdNormalParams(actor_net),
        in_keys=[observation_key, task_id_key],
        out_keys=[LOC, SCALE],
    )
    actor = ProbabilisticActor(
        params,
        in_keys=[LOC, SCALE],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": _action_bound(action_spec.space.low),
            "high": _action_bound(action_spec.space.high),
        },
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )
    qvalue = ValueOperator(
        q_net,
        in_keys=[observation_key, action_key, task_id_key],
        out_keys=[STATE_ACTION_VALUE],
    )
    return actor, qvalue


# ============================================================================================
# Initialisation and twin critics
# ============================================================================================


def init_weights_(module: nn.Module) -> nn.Module:
    """Initialise ``module`` in place as the authors' code initialises its networks.

    * ``nn.Linear`` with a bias: Xavier-uniform weight, zero bias; without a bias (PTSL
      projections, ``P_g``): zero.
    * ``BatchedLinear`` (experts, modules, heads): Xavier per member, zero bias.
    * ``TaskLinear`` (PTSL task weights): ``N(0, 1)`` weight, zero bias.
    * ``nn.Embedding``: ``N(0, 1)``.
    * any other module owning trainable parameters: its ``reset_parameters()``.

    Frozen tensors (buffers, parameters without gradient) are left alone.

    Args:
        module: any module of this package.

    Returns:
        ``module``.

    Raises:
        TypeError: a module owns trainable parameters and none of the rules above applies.
    """
    with torch.no_grad():
        for sub in module.modules():
            if not any(p.requires_grad for p in sub.parameters(recurse=False)):
                continue
            if isinstance(sub, nn.Linear):
                if sub.bias is None:
                    sub.weight.zero_()
                else:
                    nn.init.xavier_uniform_(sub.weight)
                    sub.bias.zero_()
            elif isinstance(sub, nn.Embedding):
                nn.init.normal_(sub.weight)
            elif isinstance(sub, BatchedLinear | TaskLinear) or hasattr(sub, "reset_parameters"):
                sub.reset_parameters()
            else:
                raise TypeError(
                    f"don't know how to initialise {type(sub).__name__}: give it a "
                    "reset_parameters() method"
                )
    return module


def make_qvalue_nets(qvalue: ValueOperator, num_qvalue_nets: int = 2) -> list[ValueOperator]:
    """Independently initialised copies of a Q network, for ``SACLoss(qvalue_network=...)``.

    The first element is ``qvalue`` itself; the others are deep copies re-initialised with
    :func:`init_weights_`, so the twin critics start from independent draws of the authors'
    initialisation (instead of ``SACLoss``'s uniform resampling of a single module).

    Args:
        qvalue: a Q network from :func:`make_actor_critic`.
        num_qvalue_nets: number of copies (2: twin Q).

    Returns:
        ``num_qvalue_nets`` modules with the same keys.
    """
    if isinstance(num_qvalue_nets, bool) or not isinstance(num_qvalue_nets, int):
        raise ValueError(f"num_qvalue_nets must be a positive integer, got {num_qvalue_nets!r}")
    if num_qvalue_nets < 1:
        raise ValueError(f"num_qvalue_nets must be a positive integer, got {num_qvalue_nets!r}")
    return [qvalue] + [init_weights_(copy.deepcopy(qvalue)) for _ in range(num_qvalue_nets - 1)]


# ============================================================================================
# From an env
# ============================================================================================

# What make_actor_critic_from_env reads from the env instead of taking it.
_FROM_ENV_ARGUMENTS = ("num_tasks", "observation_dim", "action_spec", "task_names")


def make_actor_critic_from_env(
    env: EnvBase, *, arch: str, **model_kwargs: object
) -> tuple[ProbabilisticActor, ValueOperator]:
    """:func:`make_actor_critic` with what the env knows read from the env.

    Reads, from a batched multi-task env such as :func:`ptsl_torchrl.envs.make_metaworld_env`'s:

    * ``task_names``: ``env.base_env.task_names`` (``None`` if the env has none);
    * ``num_tasks``: their number, else the env's batch size (``env.batch_size.numel()``);
    * ``observation_dim``: the last dimension of ``env.observation_spec[observation_key]``;
    * ``action_spec``: the *unbatched* action spec (``env.full_action_spec_unbatched``, as
      :func:`ptsl_torchrl.envs.action_spec_unbatched`).

    Args:
        env: the env the actor will act in.

    Keyword Args:
        arch: one of :data:`ARCHS`.
        **model_kwargs: every other keyword of :func:`make_actor_critic` (``observation_key``,
            ``task_id_key``, ``action_key``, the architecture's own keywords).

    Returns:
        ``(actor, qvalue)``, as :func:`make_actor_critic`.

    Raises:
        ValueError: ``num_tasks``, ``observation_dim``, ``action_spec`` or ``task_names`` is
            given as well (use :func:`make_actor_critic` to give them by hand).

    Examples:
        >>> from ptsl_torchrl.envs import make_metaworld_env
        >>> env = make_metaworld_env("MT10")  # doctest: +SKIP
        >>> actor, qvalue = make_actor_critic_from_env(env, arch="ptsl")  # doctest: +SKIP
    """
    from ptsl_torchrl.envs import action_spec_unbatched  # the envs import gymnasium

    given = [name for name in _FROM_ENV_ARGUMENTS if name in model_kwargs]
    if given:
        raise ValueError(
            f"make_actor_critic_from_env reads {', '.join(given)} from the env; do not pass "
            "them (call make_actor_critic to give every value by hand)"
        )
    observation_key = model_kwargs.get("observation_key", OBSERVATION)
    action_key = model_kwargs.get("action_key", ACTION)
    task_names = getattr(getattr(env, "base_env", env), "task_names", None)
    num_tasks = len(task_names) if task_names is not None else env.batch_size.numel()
    return make_actor_critic(
        arch=arch,
        num_tasks=num_tasks,
        observation_dim=env.observation_spec[observation_key].shape[-1],
        action_spec=(
            action_spec_unbatched(env)
            if action_key == ACTION
            else env.full_action_spec_unbatched[action_key]
        ),
        task_names=None if task_names is None else list(task_names),
        **model_kwargs,
    )
