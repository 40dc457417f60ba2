"""Tests of MultiTaskSACLoss (per-task α on TorchRL's SACLoss) and of the SAC update step."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators
from torchrl.objectives.sac import compute_rsample_log_prob

from ptsl_torchrl import keys
from ptsl_torchrl.objectives import ALPHA_PER_TASK, ENTROPY_PER_TASK, MultiTaskSACLoss
from ptsl_torchrl.update import ORDERS, make_sac_optimizers, make_sac_update

NUM_TASKS, OBS_DIM, ACT_DIM = 3, 5, 2


class _TaskMLP(nn.Module):
    """(observation (*B, O) [, action (*B, A)], task id (*B,)) -> (*B, out) via an embedding."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__()
        self.embedding = nn.Embedding(NUM_TASKS, 4)
        self.mlp = MLP(in_features=in_features + 4, out_features=out_features, num_cells=[16])

    def forward(self, observation: torch.Tensor, task_id: torch.Tensor, *rest: torch.Tensor):
        return self.mlp(torch.cat([observation, self.embedding(task_id), *rest], dim=-1))


def _make_actor() -> ProbabilisticActor:
    backbone = TensorDictSequential(
        TensorDictModule(
            _TaskMLP(OBS_DIM, 2 * ACT_DIM), [keys.OBSERVATION, keys.TASK_ID], ["params"]
        ),
        TensorDictModule(NormalParamExtractor(), ["params"], [keys.LOC, keys.SCALE]),
    )
    return ProbabilisticActor(
        backbone,
        in_keys=[keys.LOC, keys.SCALE],
        spec=Bounded(-1.0, 1.0, shape=(ACT_DIM,)),
        distribution_class=TanhNormal,
        return_log_prob=True,
    )


def _make_qvalue() -> ValueOperator:
    return ValueOperator(
        _TaskMLP(OBS_DIM + ACT_DIM, 1), in_keys=[keys.OBSERVATION, keys.TASK_ID, keys.ACTION]
    )


def _make_loss(cls=MultiTaskSACLoss, seed: int = 0, **kwargs):
    """Builds a loss (and its SoftUpdate) from networks that depend only on ``seed``."""
    torch.manual_seed(seed)
    actor, qvalue = _make_actor(), _make_qvalue()
    if cls is MultiTaskSACLoss:
        kwargs.setdefault("num_tasks", NUM_TASKS)
    else:
        kwargs.setdefault("loss_function", "l2")
    # SACLoss re-initialises the Q copies from the global RNG: seed it so both classes match.
    torch.manual_seed(seed + 1)
    loss = cls(actor, qvalue, **kwargs)
    SoftUpdate(loss, tau=0.005)
    return loss


def _batch(task_id: list[int] | torch.Tensor, seed: int = 0) -> TensorDict:
    task_id = torch.as_tensor(task_id)
    shape = task_id.shape
    g = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(*shape, 1, dtype=torch.bool)
    truncated = torch.zeros(*shape, 1, dtype=torch.bool)
    terminated.view(-1)[0] = True  # one terminal transition: no bootstrap
    truncated.view(-1)[-1] = True  # one time-limit transition: bootstraps (TD(0))
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(*shape, OBS_DIM, generator=g),
            keys.TASK_ID: task_id,
            keys.ACTION: torch.rand(*shape, ACT_DIM, generator=g) * 2 - 1,
            keys.NEXT: {
                keys.OBSERVATION: torch.randn(*shape, OBS_DIM, generator=g),
                keys.TASK_ID: task_id,
                keys.REWARD: torch.randn(*shape, 1, generator=g),
                keys.DONE: terminated | truncated,
                keys.TERMINATED: terminated,
                keys.TRUNCATED: truncated,
            },
        },
        batch_size=shape,
    )


def _params(tdparams) -> list[torch.Tensor]:
    return list(tdparams.values(include_nested=True, leaves_only=True))


def _zero_grads(loss: MultiTaskSACLoss) -> None:
    for p in loss.parameters():
        p.grad = None


BALANCED = [0, 0, 1, 1, 2, 2]


# ----------------------------------------------------------------------------------------------
# construction and outputs
def test_output_keys_and_shapes() -> None:
    loss = _make_loss()
    out = loss(_batch([0, 0, 2, 2]))
    assert set(out.keys()) == set(loss.out_keys)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        assert out[key].shape == ()
        assert torch.isfinite(out[key])
    assert out[ALPHA_PER_TASK].shape == (NUM_TASKS,)
    entropy = out[ENTROPY_PER_TASK]
    assert entropy.shape == (NUM_TASKS,)
    # Task 1 has no sample in the batch: NaN, the others are finite.
    assert entropy[1].isnan() and torch.isfinite(entropy[[0, 2]]).all()
    assert keys.TASK_ID in loss.in_keys


def test_log_alpha_and_target_entropy_are_per_task() -> None:
    loss = _make_loss(alpha_init=0.5)
    assert isinstance(loss.log_alpha, nn.Parameter)
    assert loss.log_alpha.shape == (NUM_TASKS,)
    torch.testing.assert_close(loss.log_alpha.data, torch.full((NUM_TASKS,), math.log(0.5)))
    # "auto": -|A| for every task, from the (unbatched) action spec.
    torch.testing.assert_close(loss.target_entropy, torch.full((NUM_TASKS,), -float(ACT_DIM)))
    assert sum(p is loss.log_alpha for p in loss.parameters()) == 1

    assert (_make_loss(target_entropy=-1.5).target_entropy == -1.5).all()
    per_task = _make_loss(target_entropy=[-1.0, -2.0, -3.0]).target_entropy
    torch.testing.assert_close(per_task, torch.tensor([-1.0, -2.0, -3.0]))


def test_fixed_alpha_is_a_buffer() -> None:
    loss = _make_loss(fixed_alpha=True, alpha_init=0.2)
    assert loss.log_alpha.shape == (NUM_TASKS,)
    assert all(p is not loss.log_alpha for p in loss.parameters())
    out = loss(_batch(BALANCED))
    assert not out["loss_alpha"].requires_grad
    torch.testing.assert_close(out[ALPHA_PER_TASK], torch.full((NUM_TASKS,), 0.2))


def test_max_alpha_clamps_every_task() -> None:
    loss = _make_loss(max_alpha=0.5)
    out = loss(_batch(BALANCED))
    assert (out[ALPHA_PER_TASK] <= 0.5 + 1e-6).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_tasks": 0}, "num_tasks"),
        ({"num_tasks": 2.0}, "num_tasks"),
        ({"target_entropy": [-1.0, -2.0]}, "one entry per task"),
        ({"target_entropy": "automatic"}, "target_entropy"),
        ({"alpha_loss_form": "log"}, "'alpha', 'log_alpha'"),
        ({"reduction": "median"}, "'mean', 'sum', 'none'"),
        ({"scalar_output_mode": "drop"}, "scalar_output_mode"),
        ({"value_network": nn.Identity()}, "SAC v2"),
        ({"alpha_init": 0.0}, "alpha_init"),
    ],
)
def test_bad_arguments_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _make_loss(**kwargs)


@pytest.mark.parametrize(
    ("task_id", "match"),
    [
        (torch.nn.functional.one_hot(torch.tensor(BALANCED), NUM_TASKS), "shape"),
        (torch.tensor(BALANCED, dtype=torch.float32), "integer"),
    ],
)
def test_bad_task_id_raises(task_id: torch.Tensor, match: str) -> None:
    loss = _make_loss()
    batch = _batch(BALANCED)
    batch["alpha_task"] = task_id
    loss.set_keys(task_id="alpha_task")
    with pytest.raises(ValueError, match=match):
        loss(batch)


# ----------------------------------------------------------------------------------------------
# per-task α
@pytest.mark.parametrize("alpha_loss_form", ["alpha", "log_alpha"])
def test_alpha_gradient_reaches_only_present_tasks(alpha_loss_form: str) -> None:
    loss = _make_loss(alpha_loss_form=alpha_loss_form)
    loss(_batch([0, 0, 2, 2, 2]))["loss_alpha"].backward()
    grad = loss.log_alpha.grad
    assert grad[1] == 0
    assert grad[0] != 0 and grad[2] != 0


def test_alpha_forms_agree_at_alpha_one() -> None:
    # d/dlogα [α·(-log π - H̄)] = α·(-log π - H̄) equals d/dlogα [-log α·(log π + H̄)] when α = 1.
    grads = []
    for form in ("alpha", "log_alpha"):
        loss = _make_loss(alpha_loss_form=form)
        torch.manual_seed(3)
        loss(_batch(BALANCED))["loss_alpha"].backward()
        grads.append(loss.log_alpha.grad)
    torch.testing.assert_close(grads[0], grads[1])


def test_reference_alpha_loss_formula() -> None:
    loss = _make_loss(target_entropy=[-1.0, -2.0, -3.0])
    with torch.no_grad():
        loss.log_alpha.copy_(torch.tensor([0.1, 1.0, 10.0]).log())
    log_prob = torch.tensor([-0.5, 0.3, 2.0, 1.0])
    task_id = torch.tensor([0, 1, 2, 2])
    alpha = torch.tensor([0.1, 1.0, 10.0, 10.0])
    target = torch.tensor([-1.0, -2.0, -3.0, -3.0])
    torch.testing.assert_close(loss.alpha_loss(log_prob, task_id), alpha * (-log_prob - target))


@pytest.mark.parametrize("alpha_loss_form", ["alpha", "log_alpha"])
def test_equal_alphas_reproduce_sac_loss(alpha_loss_form: str) -> None:
    ours = _make_loss(alpha_loss_form=alpha_loss_form, alpha_init=0.3)
    stock = _make_loss(SACLoss, alpha_init=0.3)
    batch = _batch(BALANCED)
    torch.manual_seed(7)
    out_ours = ours(batch.clone())
    torch.manual_seed(7)
    out_stock = stock(batch.clone())
    compared = ["loss_actor", "loss_qvalue", "alpha", "entropy"]
    if alpha_loss_form == "log_alpha":
        compared.append("loss_alpha")
    for key in compared:
        torch.testing.assert_close(out_ours[key], out_stock[key], rtol=0, atol=0, msg=key)


def test_one_task_batch_reproduces_sac_loss() -> None:
    ours = _make_loss(alpha_loss_form="log_alpha")
    with torch.no_grad():
        ours.log_alpha.copy_(torch.tensor([0.1, 0.7, 4.0]).log())
    stock = _make_loss(SACLoss)
    with torch.no_grad():
        stock.log_alpha.copy_(ours.log_alpha[1])
    batch = _batch([1, 1, 1, 1, 1])
    torch.manual_seed(7)
    out_ours = ours(batch.clone())
    torch.manual_seed(7)
    out_stock = stock(batch.clone())
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "entropy"):
        torch.testing.assert_close(out_ours[key], out_stock[key], rtol=0, atol=0, msg=key)
    torch.testing.assert_close(out_ours[ENTROPY_PER_TASK][1], out_stock["entropy"])
    out_ours["loss_alpha"].backward()
    out_stock["loss_alpha"].backward()
    torch.testing.assert_close(
        ours.log_alpha.grad,
        torch.stack([torch.tensor(0.0), stock.log_alpha.grad, torch.tensor(0.0)]),
    )


def test_target_uses_each_samples_alpha() -> None:
    gamma = 0.9
    loss = _make_loss()
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    alphas = torch.tensor([0.1, 1.0, 10.0])
    with torch.no_grad():
        loss.log_alpha.copy_(alphas.log())
    batch = _batch([2, 0, 1, 2, 0, 1])

    torch.manual_seed(11)
    target = loss._compute_target_v2(batch)

    # Same draw by hand: a' ~ π(·|s'), y = r + γ (1 - terminated) (min_k Q'_k(s', a') - α_j log π).
    torch.manual_seed(11)
    nxt = batch[keys.NEXT].copy()
    with torch.no_grad():
        with loss.actor_network_params.to_module(loss.actor_network):
            action, log_prob = compute_rsample_log_prob(loss.actor_network.get_dist(nxt))
        nxt[keys.ACTION] = action
        q = []
        for k in range(loss.num_qvalue_nets):
            with loss.target_qvalue_network_params[k].to_module(loss.qvalue_network):
                q.append(loss.qvalue_network(nxt.copy())[keys.STATE_ACTION_VALUE].squeeze(-1))
    soft_value = torch.stack(q).min(0)[0] - alphas[batch[keys.TASK_ID]] * log_prob
    not_terminated = (~nxt[keys.TERMINATED]).squeeze(-1).float()
    expected = nxt[keys.REWARD].squeeze(-1) + gamma * not_terminated * soft_value
    torch.testing.assert_close(target, expected)
    # The terminal transition's target is its reward alone.
    torch.testing.assert_close(target[0], nxt[keys.REWARD][0, 0])


def test_task_id_with_trailing_singleton_dim() -> None:
    loss = _make_loss()
    flat, column = _batch(BALANCED), _batch(BALANCED)
    column["alpha_task"] = column[keys.TASK_ID].unsqueeze(-1)
    torch.manual_seed(5)
    out_flat = loss(flat)
    loss.set_keys(task_id="alpha_task")
    torch.manual_seed(5)
    out_column = loss(column)
    for key in loss.out_keys:
        torch.testing.assert_close(out_flat[key], out_column[key], equal_nan=True)


def test_multi_dim_batch() -> None:
    loss = _make_loss()
    out = loss(_batch(torch.tensor([[0, 1, 2, 0], [1, 1, 2, 0]])))
    assert out["loss_actor"].shape == ()
    assert torch.isfinite(out[ENTROPY_PER_TASK]).all()


# ----------------------------------------------------------------------------------------------
# contracts
def test_each_loss_term_moves_only_its_parameters() -> None:
    loss = _make_loss()
    actor, critic = _params(loss.actor_network_params), _params(loss.qvalue_network_params)
    targets = _params(loss.target_qvalue_network_params)
    groups = {"actor": actor, "critic": critic, "alpha": [loss.log_alpha]}
    owner = {"loss_actor": "actor", "loss_qvalue": "critic", "loss_alpha": "alpha"}
    assert all(not p.requires_grad for p in targets)
    for term, own in owner.items():
        _zero_grads(loss)
        loss(_batch(BALANCED))[term].backward()
        for name, params in groups.items():
            touched = [p.grad is not None and p.grad.abs().sum() > 0 for p in params]
            if name == own:
                # Every tensor of the term's own group learns (all tasks are in the batch).
                assert all(touched), (term, name)
            else:
                assert not any(touched), (term, name)
        assert all(p.grad is None for p in targets)


@pytest.mark.parametrize("write_td_error", [True, False])
def test_input_tensordict_gets_only_the_td_error(write_td_error: bool) -> None:
    loss = _make_loss(write_td_error=write_td_error)
    batch = _batch(BALANCED)
    before = batch.clone()
    loss(batch)
    added = {"td_error"} if write_td_error else set()
    assert set(batch.keys(True, True)) == set(before.keys(True, True)) | added
    for key, value in before.items(True, True):
        assert torch.equal(batch[key], value), key
    if write_td_error:
        assert batch["td_error"].shape == (len(BALANCED),)
        assert not batch["td_error"].requires_grad


def test_set_keys_renames_the_task_key() -> None:
    loss = _make_loss()
    batch = _batch(BALANCED)
    # The networks keep reading "task_id"; the loss reads the α index from the renamed key.
    batch["alpha_task"] = torch.full((len(BALANCED),), 2)
    loss.set_keys(task_id="alpha_task")
    assert "alpha_task" in loss.in_keys
    loss(batch)["loss_alpha"].backward()
    grad = loss.log_alpha.grad
    assert grad[0] == 0 and grad[1] == 0 and grad[2] != 0
    with pytest.raises(KeyError, match="alpha_task"):
        loss(_batch(BALANCED))


def test_state_dict_round_trip() -> None:
    source = _make_loss(seed=0, target_entropy=[-1.0, -2.0, -3.0])
    with torch.no_grad():
        source.log_alpha.copy_(torch.tensor([0.2, 0.4, 0.8]).log())
    dest = _make_loss(seed=5)
    state = source.state_dict()
    assert state["log_alpha"].shape == (NUM_TASKS,)
    assert state["_target_entropy"].shape == (NUM_TASKS,)
    dest.load_state_dict(state)
    for key, value in source.state_dict().items():
        assert torch.equal(dest.state_dict()[key], value), key
    batch = _batch(BALANCED)
    torch.manual_seed(2)
    out_source = source(batch)
    torch.manual_seed(2)
    out_dest = dest(batch)
    for key in source.out_keys:
        torch.testing.assert_close(out_source[key], out_dest[key])


def test_soft_update_moves_targets_by_tau() -> None:
    loss = _make_loss()
    updater = SoftUpdate(loss, tau=0.005)
    with torch.no_grad():
        for p in _params(loss.qvalue_network_params):
            p.add_(1.0)
    online = [p.detach().clone() for p in _params(loss.qvalue_network_params)]
    old_target = [p.clone() for p in _params(loss.target_qvalue_network_params)]
    updater.step()
    new_target = _params(loss.target_qvalue_network_params)
    for new, old, cur in zip(new_target, old_target, online, strict=True):
        torch.testing.assert_close(new, 0.995 * old + 0.005 * cur)


def test_value_estimator_gamma_is_used() -> None:
    # γ = 0: the target is the reward, so the Q loss is Σ_k mean_b (Q_k(s_b, a_b) - r_b)².
    loss = _make_loss()
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.0)
    batch = _batch(BALANCED)
    out = loss(batch)
    reward = batch[keys.NEXT, keys.REWARD].squeeze(-1)
    expected = 0.0
    with torch.no_grad():
        for k in range(loss.num_qvalue_nets):
            with loss.qvalue_network_params[k].to_module(loss.qvalue_network):
                q = loss.qvalue_network(batch.copy())[keys.STATE_ACTION_VALUE].squeeze(-1)
            expected = expected + (q - reward).pow(2).mean()
    torch.testing.assert_close(out["loss_qvalue"].detach(), expected)


# ----------------------------------------------------------------------------------------------
# the full update step
def _flat(tdparams) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in _params(tdparams)])


def _make_update(order: str = "sequential", **kwargs):
    loss = _make_loss(**kwargs)
    optimizers = make_sac_optimizers(loss)
    update = make_sac_update(loss, optimizers, SoftUpdate(loss, tau=0.005), order=order)
    return loss, optimizers, update


@pytest.mark.parametrize("order", ORDERS)
def test_update_moves_everything(order: str) -> None:
    loss, _, update = _make_update(order)
    before = {
        "actor": _flat(loss.actor_network_params),
        "critic": _flat(loss.qvalue_network_params),
        "target": _flat(loss.target_qvalue_network_params),
        "log_alpha": loss.log_alpha.detach().clone(),
    }
    metrics = update(_batch([0, 0, 2, 2]))
    assert set(metrics.keys()) == set(loss.out_keys)
    assert not any(v.requires_grad for v in metrics.values())
    assert torch.isfinite(metrics["loss_qvalue"])
    after = {
        "actor": _flat(loss.actor_network_params),
        "critic": _flat(loss.qvalue_network_params),
        "target": _flat(loss.target_qvalue_network_params),
        "log_alpha": loss.log_alpha.detach(),
    }
    for name in ("actor", "critic", "target"):
        assert not torch.equal(before[name], after[name]), name
    # Only the temperatures of the tasks in the batch move.
    moved = before["log_alpha"] != after["log_alpha"]
    assert moved.tolist() == [True, False, True]


def test_sequential_update_follows_the_paper_order() -> None:
    # Replays the order by hand: critic step, then the actor loss against the *updated* critic.
    batch = _batch(BALANCED)
    _, _, update = _make_update("sequential")
    torch.manual_seed(4)
    metrics = update(batch)

    ref = _make_loss()
    optimizers = make_sac_optimizers(ref)
    torch.manual_seed(4)
    loss_qvalue, _ = ref.qvalue_v2_loss(batch)
    loss_qvalue.backward()
    optimizers.critic.step()
    loss_actor, _ = ref.actor_loss(batch)
    torch.testing.assert_close(metrics["loss_qvalue"], loss_qvalue.detach())
    torch.testing.assert_close(metrics["loss_actor"], loss_actor.detach())


@pytest.mark.parametrize("order", ORDERS)
def test_update_weights_the_temperature_loss_by_priority(order: str) -> None:
    # A prioritized buffer's weights reach all three losses in both orders: the α loss an update
    # reports is the loss's own forward value on the same batch and random draws.
    batch = _batch(BALANCED)
    batch["priority_weight"] = torch.tensor([0.1, 3.0, 0.5, 1.0, 2.0, 0.2])
    _, _, update = _make_update(order)
    torch.manual_seed(4)
    metrics = update(batch.clone())

    ref = _make_loss()
    torch.manual_seed(4)
    expected = ref(batch.clone())
    unweighted = _make_loss()
    torch.manual_seed(4)
    plain = unweighted(batch.exclude("priority_weight"))
    torch.testing.assert_close(metrics["loss_alpha"], expected["loss_alpha"].detach())
    assert not torch.allclose(expected["loss_alpha"], plain["loss_alpha"])


def test_update_with_fixed_alpha_and_bad_arguments() -> None:
    loss = _make_loss(fixed_alpha=True)
    optimizers = make_sac_optimizers(loss)
    assert optimizers.alpha is None
    update = make_sac_update(loss, optimizers, SoftUpdate(loss, tau=0.005))
    update(_batch(BALANCED))
    torch.testing.assert_close(loss.log_alpha, torch.zeros(NUM_TASKS))
    with pytest.raises(ValueError, match="critic_lr"):
        make_sac_optimizers(loss, critic_lr=0.0)
    with pytest.raises(ValueError, match="'sequential', 'joint'"):
        make_sac_update(loss, optimizers, SoftUpdate(loss, tau=0.005), order="alternating")


def test_optimizers_fuse_by_default_and_match_the_unfused_update() -> None:
    results = []
    for fused in (None, False):
        loss = _make_loss()
        optimizers = make_sac_optimizers(loss, fused=fused)
        assert all(o.defaults["fused"] is (fused is None) for o in optimizers)
        update = make_sac_update(loss, optimizers, SoftUpdate(loss, tau=0.005))
        torch.manual_seed(5)
        for _ in range(3):
            update(_batch(BALANCED))
        results.append(_flat(loss.actor_network_params))
    torch.testing.assert_close(results[0], results[1])


def test_optimizer_state_round_trip() -> None:
    loss, optimizers, update = _make_update()
    update(_batch(BALANCED))
    state = optimizers.state_dict()
    assert set(state) == {"actor", "critic", "alpha"}
    fresh = make_sac_optimizers(loss)
    fresh.load_state_dict(state)
    assert fresh.alpha.state_dict()["state"][0]["step"] == 1


@pytest.mark.slow
# Tracing runs through torch's and tensordict's own code paths that warn (torch.jit deprecations,
# autograd.Function instances, .grad probes of non-leaf tensors, lock_() under compile); under
# warnings-as-errors dynamo turns each into an internal error.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_compiled_update_matches_eager() -> None:
    """The whole update compiled (foreach Adam traced) after one eager update, against eager
    (fused Adam): same losses at every step and the same parameters after."""
    torch.compiler.reset()
    batch = _batch(BALANCED)
    results = []
    for compile in (False, True):
        loss = _make_loss()
        update = make_sac_update(
            loss,
            make_sac_optimizers(loss, compile=compile),
            SoftUpdate(loss, tau=0.005),
            compile=compile,
            warmup=1,
        )
        torch.manual_seed(9)
        metrics = [update(batch) for _ in range(3)]
        assert (update.compile_seconds is not None) == compile
        results.append((metrics, torch.cat([p.detach().flatten() for p in loss.parameters()])))
    (eager, eager_params), (compiled, compiled_params) = results
    for m_eager, m_compiled in zip(eager, compiled, strict=True):
        for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
            torch.testing.assert_close(m_compiled[key], m_eager[key], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(compiled_params, eager_params, rtol=1e-4, atol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need CUDA")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_cuda_graph_update_matches_eager(compile: bool) -> None:
    """The update recorded into a CUDA graph (tensordict's CudaGraphModule), compiled or not,
    against the eager update on the same device: same losses and parameters."""
    from ptsl_torchrl.update import CUDAGRAPH_WARMUP

    torch.compiler.reset()
    device = torch.device("cuda")
    batch = _batch(BALANCED).to(device)
    steps = CUDAGRAPH_WARMUP + 4  # warm-up calls, the recording, then replays
    results = []
    for graphed in (False, True):
        loss = _make_loss().to(device)
        update = make_sac_update(
            loss,
            make_sac_optimizers(loss, compile=compile and graphed, capturable=graphed),
            SoftUpdate(loss, tau=0.005),
            compile=compile and graphed,
            cudagraphs=graphed,
            warmup=1,
        )
        torch.manual_seed(9)
        metrics = [update(batch.clone()) for _ in range(steps)]
        assert (update.compile_seconds is not None) == graphed
        results.append((metrics, torch.cat([p.detach().flatten() for p in loss.parameters()])))
    (eager, eager_params), (graphed, graphed_params) = results
    for m_eager, m_graphed in zip(eager, graphed, strict=True):
        for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
            assert torch.isfinite(m_graphed[key])
            if not compile:  # inductor draws its own random numbers: equal only in law
                torch.testing.assert_close(m_graphed[key], m_eager[key], rtol=1e-4, atol=1e-5)
    if not compile:
        torch.testing.assert_close(graphed_params, eager_params, rtol=1e-4, atol=1e-5)


def test_update_warmup_runs_eager_then_times_the_first_fast_calls() -> None:
    from ptsl_torchrl.update import SACUpdate

    calls: list[str] = []
    update = SACUpdate(
        lambda batch: calls.append("eager"),
        lambda batch: calls.append("fast"),
        warmup=2,
        ready_after=2,
    )
    for _ in range(3):
        update(None)
    assert calls == ["eager", "eager", "fast"] and update.compile_seconds is None
    update(None)
    assert update.compile_seconds is not None and update.compile_seconds >= 0
    update(None)
    assert calls == ["eager", "eager", "fast", "fast", "fast"]


def test_update_rejects_bad_warmup_and_cuda_graphs_off_cuda() -> None:
    loss = _make_loss()
    optimizers = make_sac_optimizers(loss)
    target = SoftUpdate(loss, tau=0.005)
    with pytest.raises(ValueError, match="warmup must be a non-negative integer"):
        make_sac_update(loss, optimizers, target, compile=True, warmup=-1)
    with pytest.raises(ValueError, match="needs the loss's parameters on a CUDA device"):
        make_sac_update(loss, optimizers, target, cudagraphs=True)
    assert make_sac_update(loss, optimizers, target, warmup=3).compile_seconds is None


# ----------------------------------------------------------------------------------------------
# the project's architectures
_SMALL_ARCH_KWARGS = {
    "mtsac": {"hidden_dim": 16, "num_layers": 2},
    "mtmhsac": {"hidden_dim": 16, "num_layers": 2},
    "softmod": {"hidden_dim": 16},
    "care": {"hidden_dim": 16, "num_layers": 2},
    "care_ptsl": {"hidden_dim": 16, "num_layers": 2, "ptsl_dim": 4},
    "ptsl": {"hidden_dim": 16, "num_layers": 2, "ptsl_dim": 4},
}


@pytest.mark.parametrize("arch", sorted(_SMALL_ARCH_KWARGS))
def test_update_runs_on_every_architecture(arch: str) -> None:
    from ptsl_torchrl.models import ARCHS, make_actor_critic, make_qvalue_nets
    from ptsl_torchrl.modules import grouped_task_ids, metaworld_task_names
    from ptsl_torchrl.targets import make_target_updater

    assert set(ARCHS) == set(_SMALL_ARCH_KWARGS)
    num_tasks, obs_dim = 10, 39
    torch.manual_seed(0)
    actor, qvalue = make_actor_critic(
        arch=arch,
        num_tasks=num_tasks,
        observation_dim=obs_dim,
        action_spec=Bounded(-1.0, 1.0, shape=(4,)),
        task_names=metaworld_task_names("MT10"),
        **_SMALL_ARCH_KWARGS[arch],
    )
    loss = MultiTaskSACLoss(actor, make_qvalue_nets(qvalue), num_tasks=num_tasks)
    update = make_sac_update(
        loss,
        make_sac_optimizers(loss),
        make_target_updater(loss, tau=0.005, tau_encoder=0.05),
    )
    task_id = grouped_task_ids(40, num_tasks)[:36]  # task-major, tasks 0-8 only
    batch = TensorDict(
        {
            keys.OBSERVATION: torch.randn(36, obs_dim),
            keys.TASK_ID: task_id,
            keys.ACTION: torch.rand(36, 4) * 2 - 1,
            keys.NEXT: {
                keys.OBSERVATION: torch.randn(36, obs_dim),
                keys.TASK_ID: task_id,
                keys.REWARD: torch.randn(36, 1),
                keys.DONE: torch.zeros(36, 1, dtype=torch.bool),
                keys.TERMINATED: torch.zeros(36, 1, dtype=torch.bool),
                keys.TRUNCATED: torch.zeros(36, 1, dtype=torch.bool),
            },
        },
        batch_size=[36],
    )
    before = batch.clone()
    log_alpha = loss.log_alpha.detach().clone()
    for _ in range(2):
        metrics = update(batch)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        assert torch.isfinite(metrics[key]), key
    assert (loss.log_alpha.detach() != log_alpha).tolist() == [True] * 9 + [False]
    assert (batch == before).all()


def test_update_reports_the_alpha_its_losses_used() -> None:
    loss, _, update = _make_update("sequential", alpha_init=0.5)
    metrics = update(_batch(BALANCED))
    torch.testing.assert_close(metrics[ALPHA_PER_TASK], torch.full((NUM_TASKS,), 0.5))
    assert not torch.equal(loss.log_alpha.detach().exp(), metrics[ALPHA_PER_TASK])
