"""Tests for the actor / critic factories: the TensorDict contract and SACLoss compatibility."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss

from ptsl_torchrl.keys import ACTION, LOC, OBSERVATION, SCALE, STATE_ACTION_VALUE, TASK_ID
from ptsl_torchrl.models import (
    ARCHS,
    LOG_STD_MAX,
    LOG_STD_MIN,
    TanhLogStdNormalParams,
    init_weights_,
    make_actor_critic,
    make_encoder_trunk_networks,
    make_networks,
    make_qvalue_nets,
)
from ptsl_torchrl.modules import PTSLBackbone, grouped_task_ids
from ptsl_torchrl.modules.task_embeddings import metaworld_task_names

T = 10
OBS = 39
ACTION_SPEC = Bounded(-1.0, 1.0, shape=(4,))
NAMES = metaworld_task_names("MT10")
# Small versions of every architecture (the contract does not depend on the sizes).
SMALL = {
    "mtsac": {"hidden_dim": 32, "num_layers": 2},
    "mtmhsac": {"hidden_dim": 32, "num_layers": 2},
    "softmod": {"hidden_dim": 32},
    "care": {"hidden_dim": 32, "num_layers": 2},
    "care_ptsl": {"hidden_dim": 32, "num_layers": 2, "ptsl_dim": 8},
    "ptsl": {"hidden_dim": 32, "num_layers": 2, "ptsl_dim": 8},
}
COMPILE_WARNING = "ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"
TARGET_WARNING = "ignore:No target network updater has been associated:UserWarning"


def _build(arch: str, **overrides):
    torch.manual_seed(0)
    return make_actor_critic(
        arch=arch,
        num_tasks=T,
        observation_dim=OBS,
        action_spec=ACTION_SPEC,
        task_names=NAMES,
        **(SMALL[arch] | overrides),
    )


def _batch(batch_shape, *, grouped: bool = False) -> TensorDict:
    n = math.prod(batch_shape)
    task_id = grouped_task_ids(n, T) if grouped else torch.randint(T, (n,))
    return TensorDict(
        {OBSERVATION: torch.randn(*batch_shape, OBS), TASK_ID: task_id.reshape(batch_shape)},
        batch_size=batch_shape,
    )


def _sac_batch(batch_size: int, *, grouped: bool) -> TensorDict:
    td = _batch((batch_size,), grouped=grouped)
    nxt = _batch((batch_size,))
    nxt[TASK_ID] = td[TASK_ID]
    nxt["reward"] = torch.randn(batch_size, 1)
    nxt["done"] = torch.zeros(batch_size, 1, dtype=torch.bool)
    nxt["terminated"] = torch.zeros(batch_size, 1, dtype=torch.bool)
    nxt["truncated"] = torch.zeros(batch_size, 1, dtype=torch.bool)
    td[ACTION] = torch.rand(batch_size, 4) * 2 - 1
    td["next"] = nxt
    return td


def test_archs_are_the_documented_ones():
    assert set(ARCHS) == {"mtsac", "mtmhsac", "softmod", "care", "care_ptsl", "ptsl"}


@pytest.mark.parametrize("trunk", ["mlp", "ptsl", "multi_head"])
@pytest.mark.parametrize("encoder", ["none", "one_hot", "care"])
def test_every_encoder_and_trunk_combine(encoder, trunk):
    care = {"num_experts": 2, "encoder_hidden_dim": 8, "feature_dim": 8, "task_encoding_dim": 8}
    care["detach_task_encoding_in_attention"] = False
    trunk_kwargs = {"hidden_dim": 16, "num_layers": 2}
    if trunk == "ptsl":
        trunk_kwargs["ptsl_dim"] = 4
    actor, q = make_encoder_trunk_networks(
        encoder=encoder,
        trunk=trunk,
        num_tasks=T,
        observation_dim=OBS,
        action_dim=4,
        task_names=NAMES,
        encoder_kwargs=care if encoder == "care" else None,
        trunk_kwargs=trunk_kwargs,
    )
    obs, action, task_id = torch.randn(5, OBS), torch.rand(5, 4), torch.randint(T, (5,))
    assert actor(obs, task_id).shape == (5, 8)
    assert q(obs, action, task_id).shape == (5, 1)
    assert actor.encoder is not q.encoder or encoder == "none"


def test_encoder_trunk_rejects_unknown_parts():
    common = {"num_tasks": T, "observation_dim": OBS, "action_dim": 4}
    with pytest.raises(ValueError, match="encoder must be one of"):
        make_encoder_trunk_networks(encoder="film", trunk="mlp", **common)
    with pytest.raises(ValueError, match="trunk must be one of"):
        make_encoder_trunk_networks(encoder="none", trunk="moe", **common)


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_actor_contract(arch):
    actor, _ = _build(arch)
    assert actor.in_keys == [OBSERVATION, TASK_ID]
    assert {LOC, SCALE, ACTION, "action_log_prob"} <= set(actor.out_keys)
    for batch_shape in [(), (5,), (T, 3)]:
        out = actor(_batch(batch_shape))
        assert out[ACTION].shape == (*batch_shape, 4)
        assert out["action_log_prob"].shape == batch_shape
        assert out[ACTION].abs().max() <= 1.0
        assert torch.isfinite(out["action_log_prob"]).all()


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_qvalue_contract(arch):
    _, qvalue = _build(arch)
    assert qvalue.in_keys == [OBSERVATION, ACTION, TASK_ID]
    assert qvalue.out_keys == [STATE_ACTION_VALUE]
    for batch_shape in [(), (5,), (T, 3)]:
        td = _batch(batch_shape)
        td[ACTION] = torch.rand(*batch_shape, 4)
        assert qvalue(td)[STATE_ACTION_VALUE].shape == (*batch_shape, 1)


def test_actor_exploration_modes():
    actor, _ = _build("care_ptsl")
    td = _batch((6,))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = actor(td.clone())
        b = actor(td.clone())
    torch.testing.assert_close(a[ACTION], a[LOC].tanh())
    torch.testing.assert_close(a[ACTION], b[ACTION])
    # The default is a random sample.
    c, d = actor(td.clone()), actor(td.clone())
    assert not torch.allclose(c[ACTION], d[ACTION])


def test_log_std_mapping():
    class Raw(nn.Module):
        def forward(self, observation, task_id):
            return observation

    raw = torch.tensor([[0.0, 0.0, -50.0, 50.0, 0.3, -1.0]])
    loc, scale = TanhLogStdNormalParams(Raw())(raw, None)
    torch.testing.assert_close(loc, raw[:, :3])
    log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw[:, 3:]) + 1)
    torch.testing.assert_close(scale.log(), log_std)
    assert (LOG_STD_MIN, LOG_STD_MAX) == (-20.0, 2.0)
    with pytest.raises(ValueError, match="log_std_max"):
        TanhLogStdNormalParams(Raw(), log_std_min=1.0, log_std_max=1.0)


@pytest.mark.filterwarnings(TARGET_WARNING)
@pytest.mark.parametrize("grouped", [False, True])
@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_runs_inside_sac_loss(arch, grouped):
    actor, qvalue = _build(arch)
    loss = SACLoss(actor, make_qvalue_nets(qvalue), loss_function="l2")
    out = loss(_sac_batch(20, grouped=grouped))
    total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in loss.parameters() if p.requires_grad and p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    # Both stacked critics receive a gradient.
    q_grads = [p.grad for p in loss.qvalue_network_params.values(True, True) if p.grad is not None]
    assert any(g[0].abs().sum() > 0 for g in q_grads)
    assert any(g[1].abs().sum() > 0 for g in q_grads)


def test_custom_keys():
    actor, qvalue = make_actor_critic(
        arch="ptsl",
        num_tasks=T,
        observation_dim=OBS,
        action_spec=ACTION_SPEC,
        observation_key="state",
        task_id_key=("task", "id"),
        action_key="act",
        **SMALL["ptsl"],
    )
    assert actor.in_keys == ["state", ("task", "id")]
    assert qvalue.in_keys == ["state", "act", ("task", "id")]
    td = TensorDict(
        {"state": torch.randn(3, OBS), "task": {"id": torch.tensor([0, 4, 9])}}, batch_size=[3]
    )
    td = qvalue(actor(td))
    assert td["act"].shape == (3, 4)
    assert td[STATE_ACTION_VALUE].shape == (3, 1)


def test_one_hot_task_id_option():
    actor, _ = _build("mtsac", one_hot_task_id=True)
    assert actor.module[0].module.net.trunk.in_dim == OBS + T
    td = _batch((4,))
    td[TASK_ID] = torch.zeros(4, dtype=torch.long)
    a = actor.module[0](td.clone())[LOC]
    td[TASK_ID] = torch.full((4,), 3)
    b = actor.module[0](td.clone())[LOC]
    assert not torch.allclose(a, b)  # the task id now enters the network
    # Without the option, MT-SAC ignores the task id (only alpha is per task).
    actor, _ = _build("mtsac")
    td[TASK_ID] = torch.zeros(4, dtype=torch.long)
    a = actor.module[0](td.clone())[LOC]
    td[TASK_ID] = torch.full((4,), 3)
    torch.testing.assert_close(a, actor.module[0](td.clone())[LOC])


def test_errors():
    with pytest.raises(ValueError, match="arch must be one of"):
        make_actor_critic(arch="sac", num_tasks=T, observation_dim=OBS, action_spec=ACTION_SPEC)
    with pytest.raises(TypeError, match="hiden_dim"):
        make_actor_critic(
            arch="mtsac", num_tasks=T, observation_dim=OBS, action_spec=ACTION_SPEC, hiden_dim=3
        )
    with pytest.raises(ValueError, match="unbatched"):
        make_actor_critic(
            arch="mtsac",
            num_tasks=T,
            observation_dim=OBS,
            action_spec=Bounded(-1.0, 1.0, shape=(T, 4)),
        )
    with pytest.raises(ValueError, match="Bounded"):
        make_actor_critic(
            arch="mtsac", num_tasks=T, observation_dim=OBS, action_spec=Unbounded(shape=(4,))
        )
    with pytest.raises(ValueError, match="task_names"):
        make_actor_critic(arch="care", num_tasks=T, observation_dim=OBS, action_spec=ACTION_SPEC)
    with pytest.raises(ValueError, match="task_names"):
        make_actor_critic(
            arch="care_ptsl",
            num_tasks=T,
            observation_dim=OBS,
            action_spec=ACTION_SPEC,
            task_names=NAMES[:3],
        )
    with pytest.raises(ValueError, match="residual must be one of"):
        _build("ptsl", residual="product")


def test_qvalue_copies_are_independent_and_reference_initialised():
    _, qvalue = _build("care_ptsl", hidden_dim=64, ptsl_dim=16)
    q1, q2 = make_qvalue_nets(qvalue)
    assert q1 is qvalue
    p1, p2 = dict(q1.named_parameters()), dict(q2.named_parameters())
    assert p1.keys() == p2.keys()
    backbone = q2.module.trunk
    assert isinstance(backbone, PTSLBackbone)
    assert all(torch.count_nonzero(p.weight) == 0 for p in backbone.projections.values())
    ts = backbone.task_specific[0].weight
    assert abs(ts.std().item() - 1.0) < 0.1  # N(0, 1), not a uniform resample
    assert not torch.equal(p1["module.trunk.shared.0.weight"], p2["module.trunk.shared.0.weight"])
    # The frozen language embeddings are buffers and stay identical.
    torch.testing.assert_close(
        q1.module.encoder.task_encoder.embeddings, q2.module.encoder.task_encoder.embeddings
    )
    assert len(make_qvalue_nets(qvalue, num_qvalue_nets=3)) == 3
    with pytest.raises(ValueError, match="num_qvalue_nets"):
        make_qvalue_nets(qvalue, num_qvalue_nets=0)


def test_init_weights_rejects_unknown_parameters():
    class Odd(nn.Module):
        def __init__(self):
            super().__init__()
            self.scale = nn.Parameter(torch.ones(3))

    with pytest.raises(TypeError, match="Odd"):
        init_weights_(nn.Sequential(Odd()))
    lin = nn.Linear(3, 3, bias=False)
    assert torch.count_nonzero(init_weights_(lin).weight) == 0


@pytest.mark.slow
@pytest.mark.filterwarnings(COMPILE_WARNING)
@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_networks_compile(arch):
    torch._dynamo.reset()
    torch.manual_seed(0)
    actor, q = make_networks(
        arch=arch, num_tasks=T, observation_dim=OBS, action_dim=4, task_names=NAMES, **SMALL[arch]
    )
    obs, action = torch.randn(2 * T, OBS), torch.rand(2 * T, 4)
    compiled_a = torch.compile(actor, fullgraph=True)
    compiled_q = torch.compile(q, fullgraph=True)
    grouped = grouped_task_ids(2 * T, T)
    # One compiled graph serves both layouts: the grouped check is part of it (torch.cond).
    for task_id in (grouped, grouped[torch.randperm(2 * T)]):
        got_a = compiled_a(obs, task_id)
        got_q = compiled_q(obs, action, task_id)
        torch.testing.assert_close(got_a, actor(obs, task_id), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(got_q, q(obs, action, task_id), rtol=1e-5, atol=1e-5)


def _wake(module: nn.Module) -> None:
    """Give the zero-initialised PTSL projections values, so that task branches contribute."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "projections" in name:
                p.normal_(0.0, 0.3)


@pytest.mark.parametrize("arch", ["care_ptsl", "ptsl", "care"])
def test_shuffled_batches_get_the_per_row_values(arch):
    """A batch whose ids are not task-grouped takes the general path, with the right values.

    The rows of a task-balanced 260-row batch (26 per task), shuffled: each Q value equals
    the network's value for that row alone, and the unshuffled batch's (grouped path) row.
    """
    _, qvalue = _build(arch)
    qvalue.double()  # float64: differences of arithmetic order stay far below the tolerance
    _wake(qvalue)
    td = _batch((260,), grouped=True)
    td[ACTION] = torch.rand(260, 4) * 2 - 1
    td = td.apply(lambda t: t.double() if t.is_floating_point() else t)
    perm = torch.randperm(260)
    with torch.no_grad():
        grouped = qvalue(td.clone())[STATE_ACTION_VALUE]
        shuffled = qvalue(td[perm].clone())[STATE_ACTION_VALUE]
        alone = torch.cat([qvalue(td[i : i + 1].clone())[STATE_ACTION_VALUE] for i in perm])
    torch.testing.assert_close(shuffled, alone)
    torch.testing.assert_close(shuffled, grouped[perm])


@pytest.mark.slow
# Tracing runs through torch's and tensordict's own code paths that warn (torch.jit deprecations,
# autograd.Function instances, .grad probes of non-leaf tensors, lock_() under compile); under
# warnings-as-errors dynamo turns each into an internal error.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_compiled_update_matches_eager():
    """The full CARE+PTSL SAC update under torch.compile, on grouped and shuffled batches."""
    from ptsl_torchrl.objectives import MultiTaskSACLoss
    from ptsl_torchrl.targets import make_target_updater
    from ptsl_torchrl.update import make_sac_optimizers, make_sac_update

    torch._dynamo.reset()
    torch.manual_seed(3)
    grouped = _sac_batch(2 * T, grouped=True)
    shuffled = grouped[torch.randperm(2 * T)].clone()
    results = []
    for compile in (False, True):
        actor, qvalue = _build("care_ptsl")
        _wake(actor)
        _wake(qvalue)
        loss = MultiTaskSACLoss(actor, make_qvalue_nets(qvalue), num_tasks=T)
        update = make_sac_update(
            loss,
            make_sac_optimizers(loss),
            make_target_updater(loss, tau=0.005, tau_encoder=0.05),
            compile=compile,
        )
        torch.manual_seed(9)
        metrics = [update(batch) for batch in (grouped, shuffled, grouped)]
        params = torch.cat([p.detach().flatten() for p in loss.parameters()])
        results.append((metrics, params))
    (eager, eager_params), (compiled, compiled_params) = results
    # Each update's losses are computed from the parameters the previous ones left.
    for m_eager, m_compiled in zip(eager, compiled, strict=True):
        for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
            torch.testing.assert_close(m_compiled[key], m_eager[key], rtol=1e-4, atol=1e-5)
    # Adam moves a parameter by about lr = 3e-4 whatever its gradient's size, so a gradient at
    # rounding level (a few of the 250k) can step either way: up to 3 steps apart.
    torch.testing.assert_close(compiled_params, eager_params, rtol=1e-4, atol=3 * 3.5e-4)


if __name__ == "__main__":
    pytest.main([__file__])
