"""MultiTaskSACLoss as a drop-in for TorchRL's SACLoss.

With ``num_tasks=1`` and SACLoss's two differing defaults set back (``loss_function``,
``alpha_loss_form="log_alpha"``), both losses are built from the same networks and arguments,
run on the same batch with the same random draws, and must give the same output keys and
values, the same ``td_error``, the same gradients and, after an optimizer and target step, the
same parameters. The same operations run in the same order, so the comparisons are exact.
"""

from __future__ import annotations

import inspect
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictPrioritizedReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from ptsl_torchrl import keys
from ptsl_torchrl.objectives import ALPHA_PER_TASK, ENTROPY_PER_TASK, MultiTaskSACLoss

OBS_DIM, ACT_DIM, BATCH = 3, 2, 6
EXACT = {"rtol": 0.0, "atol": 0.0}
#: SACLoss's own defaults where MultiTaskSACLoss's differ (the paper code's choices).
SACLOSS_DEFAULTS = {"loss_function": "smooth_l1", "alpha_loss_form": "log_alpha"}


class _Shared(nn.Module):
    """An encoder shared by the actor and the critic (for ``separate_losses``)."""

    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(OBS_DIM, 4)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.linear(observation))


def _networks(seed: int = 0, *, shared: bool = False, spec: bool = True):
    torch.manual_seed(seed)
    encoder = _Shared() if shared else None
    feature_key, feature_dim = ("feature", 4) if shared else (keys.OBSERVATION, OBS_DIM)
    actor_modules = [
        TensorDictModule(MLP(feature_dim, 2 * ACT_DIM, num_cells=[8]), [feature_key], ["params"]),
        TensorDictModule(NormalParamExtractor(), ["params"], [keys.LOC, keys.SCALE]),
    ]
    q_modules = [
        ValueOperator(MLP(feature_dim + ACT_DIM, 1, num_cells=[8]), [feature_key, keys.ACTION])
    ]
    if shared:
        encoder_module = TensorDictModule(encoder, [keys.OBSERVATION], [feature_key])
        actor_modules.insert(0, encoder_module)
        q_modules.insert(0, encoder_module)
    actor = ProbabilisticActor(
        TensorDictSequential(*actor_modules),
        in_keys=[keys.LOC, keys.SCALE],
        spec=Bounded(-1.0, 1.0, shape=(ACT_DIM,)) if spec else None,
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    qvalue = q_modules[0] if not shared else TensorDictSequential(*q_modules)
    return actor, qvalue


def _pair(*, shared: bool = False, spec: bool = True, estimator: dict | None = None, **kwargs):
    """(SACLoss, MultiTaskSACLoss with one task) from equal networks and equal arguments."""
    losses = []
    for cls in (SACLoss, MultiTaskSACLoss):
        actor, qvalue = _networks(shared=shared, spec=spec)
        cls_kwargs = dict(kwargs)
        if cls is MultiTaskSACLoss:
            cls_kwargs = {**SACLOSS_DEFAULTS, **cls_kwargs}
        torch.manual_seed(1)  # SACLoss re-draws the Q copies from the global RNG
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # reduction="none" without a mode
            loss = cls(actor, qvalue, **cls_kwargs)
        if estimator is not None:
            loss.make_value_estimator(**estimator)
        if any(name.startswith("target_") for name, _ in loss.named_children()):
            SoftUpdate(loss, tau=0.1)
        losses.append(loss)
    return losses


def _batch(seed: int = 0, *, shape: tuple[int, ...] = (BATCH,)) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(*shape, 1, dtype=torch.bool)
    truncated = torch.zeros(*shape, 1, dtype=torch.bool)
    terminated.view(-1)[0] = True
    truncated.view(-1)[-1] = True
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(*shape, OBS_DIM, generator=g),
            keys.ACTION: torch.rand(*shape, ACT_DIM, generator=g) * 2 - 1,
            "priority_weight": torch.rand(*shape, generator=g) + 0.5,
            keys.NEXT: {
                keys.OBSERVATION: torch.randn(*shape, OBS_DIM, generator=g),
                keys.REWARD: torch.randn(*shape, 1, generator=g),
                keys.DONE: terminated | truncated,
                keys.TERMINATED: terminated,
                keys.TRUNCATED: truncated,
            },
        },
        batch_size=shape,
    )


def _grads(loss) -> dict[str, torch.Tensor]:
    return {
        name: (torch.zeros_like(p) if p.grad is None else p.grad.clone())
        for name, p in loss.named_parameters()
    }


def _assert_same_output(stock_out, ours_out) -> None:
    stock_keys = set(stock_out.keys())
    assert set(ours_out.keys()) - stock_keys <= {ALPHA_PER_TASK, ENTROPY_PER_TASK}
    assert stock_keys <= set(ours_out.keys())
    assert ours_out.batch_size == stock_out.batch_size
    for key in stock_keys:
        stock_value, ours_value = stock_out.get(key), ours_out.get(key)
        if not isinstance(stock_value, torch.Tensor):  # scalar_output_mode="non_tensor"
            stock_value, ours_value = stock_out[key], ours_out[key]
        torch.testing.assert_close(ours_value, stock_value, **EXACT, msg=key)


def _train_step(loss, batch: TensorDict, updater: SoftUpdate | None, optimizer) -> TensorDict:
    torch.manual_seed(7)
    out = loss(batch)
    total = sum(out[k].sum() for k in ("loss_actor", "loss_qvalue", "loss_alpha"))
    optimizer.zero_grad()
    total.backward()
    grads = _grads(loss)
    optimizer.step()
    if updater is not None:
        updater.step()
    return out, grads


OPTIONS = {
    "defaults": {},
    "l2": {"loss_function": "l2"},
    "l1": {"loss_function": "l1"},
    "delay_actor": {"delay_actor": True},
    "no_delay_value": {"delay_value": False},
    "no_delay_qvalue": {"delay_qvalue": False},
    "skip_done_states": {"skip_done_states": True},
    "prioritized_weights_on": {"use_prioritized_weights": True},
    "prioritized_weights_off": {"use_prioritized_weights": False},
    "sum": {"reduction": "sum"},
    "reduction_None": {"reduction": None},
    "none_exclude": {"reduction": "none", "scalar_output_mode": "exclude"},
    "none_non_tensor": {"reduction": "none", "scalar_output_mode": "non_tensor"},
    "none_default_mode": {"reduction": "none"},
    "fixed_alpha": {"fixed_alpha": True, "alpha_init": 0.3},
    "clamped_alpha": {"alpha_init": 2.0, "max_alpha": 1.5, "min_alpha": 0.1},
    "target_entropy": {"target_entropy": -1.5},
    "action_spec": {"action_spec": Bounded(-1.0, 1.0, shape=(3,))},
    "three_q": {"num_qvalue_nets": 3},
    "deactivate_vmap": {"deactivate_vmap": True},
    "separate_losses": {"separate_losses": True, "shared": True},
    "shared_not_separate": {"shared": True},
    "td_lambda": {
        "estimator": {"value_type": ValueEstimators.TDLambda, "gamma": 0.9, "lmbda": 0.5}
    },
    "combined": {
        "loss_function": "l2",
        "delay_actor": True,
        "skip_done_states": True,
        "use_prioritized_weights": False,
        "reduction": "sum",
        "alpha_init": 0.5,
    },
}


@pytest.mark.parametrize("name", sorted(OPTIONS))
def test_one_task_training_step_equals_sacloss(name: str) -> None:
    stock, ours = _pair(**OPTIONS[name])
    assert ours.log_alpha.shape == stock.log_alpha.shape == ()
    assert type(ours.log_alpha) is type(stock.log_alpha)
    assert sorted(ours.in_keys, key=str) == sorted(stock.in_keys, key=str)
    stock_state, ours_state = stock.state_dict(), ours.state_dict()
    assert stock_state.keys() == ours_state.keys()
    for key, value in stock_state.items():
        torch.testing.assert_close(ours_state[key], value, **EXACT, msg=key)

    batch = _batch()
    steps = []
    for loss in (stock, ours):
        has_targets = any(n.startswith("target_") for n, _ in loss.named_children())
        updater = SoftUpdate(loss, tau=0.1) if has_targets else None
        optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
        run_batch = batch.clone()
        out, grads = _train_step(loss, run_batch, updater, optimizer)
        steps.append((out, grads, run_batch))
    (stock_out, stock_grads, stock_batch), (ours_out, ours_grads, ours_batch) = steps
    _assert_same_output(stock_out, ours_out)
    assert stock_grads.keys() == ours_grads.keys()
    for key, grad in stock_grads.items():
        torch.testing.assert_close(ours_grads[key], grad, **EXACT, msg=key)
    torch.testing.assert_close(ours_batch["td_error"], stock_batch["td_error"], **EXACT)
    # After the optimizer and target steps, every parameter and buffer is still equal.
    for key, value in stock.state_dict().items():
        torch.testing.assert_close(ours.state_dict()[key], value, **EXACT, msg=key)


def test_prioritized_weights_change_the_loss_only_when_used() -> None:
    batch = _batch()
    values = {}
    for mode in ("auto", False):
        _, ours = _pair(use_prioritized_weights=mode)
        torch.manual_seed(7)
        values[mode] = ours(batch.clone())["loss_qvalue"]
        torch.manual_seed(7)
        values[mode, "unweighted"] = ours(batch.exclude("priority_weight"))["loss_qvalue"]
    torch.testing.assert_close(values[False], values[False, "unweighted"], **EXACT)
    torch.testing.assert_close(values["auto", "unweighted"], values[False], **EXACT)
    assert not torch.equal(values["auto"], values[False])


def test_multi_dim_batch_equals_sacloss() -> None:
    stock, ours = _pair()
    batch = _batch(shape=(2, 3))
    outs = []
    for loss in (stock, ours):
        torch.manual_seed(3)
        outs.append(loss(batch.clone()))
    _assert_same_output(*outs)


def test_task_id_is_optional_with_one_task() -> None:
    _, ours = _pair()
    batch = _batch()
    torch.manual_seed(3)
    without = ours(batch.clone())
    with_ids = batch.clone()
    with_ids[keys.TASK_ID] = torch.zeros(BATCH, dtype=torch.long)
    torch.manual_seed(3)
    with_zeros = ours(with_ids)
    for key in ours.out_keys:
        torch.testing.assert_close(with_zeros[key], without[key], **EXACT)
    assert keys.TASK_ID not in ours.in_keys
    torch.testing.assert_close(without[ENTROPY_PER_TASK], without["entropy"].reshape(1))
    torch.testing.assert_close(without[ALPHA_PER_TASK], without["alpha"].reshape(1))


# ----------------------------------------------------------------------------------------------
# signature and construction
def test_every_sacloss_argument_is_accepted_with_its_default() -> None:
    stock = inspect.signature(SACLoss.__init__).parameters
    ours = inspect.signature(MultiTaskSACLoss.__init__).parameters
    assert list(ours)[: list(stock).index("value_network") + 1] == list(stock)[:4]
    for name, param in stock.items():
        assert name in ours, name
        assert ours[name].kind == param.kind, name
        if name not in SACLOSS_DEFAULTS:
            assert ours[name].default == param.default, name
    assert ours["loss_function"].default == "l2"
    assert ours["alpha_loss_form"].default == "alpha"
    assert ours["num_tasks"].default == 1


def test_value_network_none_is_v2_and_a_module_is_refused() -> None:
    actor, qvalue = _networks()
    MultiTaskSACLoss(actor, qvalue, None)
    value = ValueOperator(MLP(OBS_DIM, 1, num_cells=[8]), [keys.OBSERVATION])
    with pytest.raises(ValueError, match="SAC v2"):
        MultiTaskSACLoss(actor, qvalue, value)


@pytest.mark.parametrize(
    ("kwargs", "error"), [({"gamma": 0.9}, TypeError), ({"priority_key": "p"}, RuntimeError)]
)
def test_deprecated_arguments_raise_as_in_sacloss(kwargs: dict, error: type) -> None:
    for cls in (SACLoss, MultiTaskSACLoss):
        actor, qvalue = _networks()
        with pytest.raises(error):
            cls(actor, qvalue, **kwargs)


def test_reduction_none_warns_as_sacloss() -> None:
    actor, qvalue = _networks()
    with pytest.warns(UserWarning, match="scalar_output_mode"):
        MultiTaskSACLoss(actor, qvalue, reduction="none")


def test_auto_target_entropy_is_lazy_without_a_spec() -> None:
    stock, ours = _pair(spec=False)  # neither fails at construction
    for loss in (stock, ours):
        with pytest.raises(RuntimeError, match="Cannot infer the dimensionality"):
            loss(_batch())
    stock, ours = _pair(spec=False, target_entropy=-1.0)
    torch.manual_seed(0)
    stock_out = stock(_batch())
    torch.manual_seed(0)
    _assert_same_output(stock_out, ours(_batch()))


def test_sacloss_state_dict_loads() -> None:
    stock, _ = _pair()
    with torch.no_grad():
        stock.log_alpha.fill_(-0.7)
    _, ours = _pair(loss_function="l2")
    ours.load_state_dict(stock.state_dict())
    assert ours.log_alpha.shape == ()
    torch.testing.assert_close(ours.log_alpha.detach(), torch.tensor(-0.7))
    stock.load_state_dict(ours.state_dict())

    # Several tasks: the scalar temperature and target entropy go to every task.
    actor, qvalue = _networks()
    torch.manual_seed(1)
    multi = MultiTaskSACLoss(actor, qvalue, num_tasks=3)
    SoftUpdate(multi, tau=0.1)
    multi.load_state_dict(stock.state_dict())
    torch.testing.assert_close(multi.log_alpha.detach(), torch.full((3,), -0.7))
    torch.testing.assert_close(multi.target_entropy, torch.full((3,), -float(ACT_DIM)))


def test_one_entry_log_alpha_state_loads_into_one_task() -> None:
    _, ours = _pair()
    state = ours.state_dict()
    state["log_alpha"] = torch.tensor([0.25])
    state["_target_entropy"] = torch.tensor([-1.0])
    ours.load_state_dict(state)
    assert ours.log_alpha.shape == () and ours.target_entropy.shape == ()
    assert ours.log_alpha.item() == 0.25 and ours.target_entropy.item() == -1.0


# ----------------------------------------------------------------------------------------------
# several tasks
NUM_TASKS = 3


def _multi_task_batch(task_id: torch.Tensor, seed: int = 0) -> TensorDict:
    batch = _batch(seed, shape=tuple(task_id.shape))
    batch[keys.TASK_ID] = task_id
    batch[keys.NEXT, keys.TASK_ID] = task_id
    return batch


def test_batched_action_spec_is_refused() -> None:
    actor, qvalue = _networks()
    batched = Bounded(-1.0, 1.0, shape=(NUM_TASKS, ACT_DIM))
    with pytest.raises(ValueError, match=r"batched over the 3 tasks.*-6 per task instead of -2"):
        MultiTaskSACLoss(actor, qvalue, num_tasks=NUM_TASKS, action_spec=batched)
    actor.spec[keys.ACTION] = batched
    with pytest.raises(ValueError, match="action_spec_unbatched"):
        MultiTaskSACLoss(actor, qvalue, num_tasks=NUM_TASKS)
    # An explicit target entropy does not read the spec.
    MultiTaskSACLoss(actor, qvalue, num_tasks=NUM_TASKS, target_entropy=-2.0)


class _Tree:
    """Flat stand-in for TorchRL's C++ segment trees, where that extension does not load."""

    def __init__(self, size: int, reduce: str, dtype: torch.dtype) -> None:
        fill = 0.0 if reduce == "sum" else float("inf")
        self.values = torch.full((size,), fill, dtype=dtype)
        self.reduce = reduce

    def __getitem__(self, index):
        return self.values[torch.as_tensor(index)]

    def __setitem__(self, index, value) -> None:
        self.values[torch.as_tensor(index)] = torch.as_tensor(value, dtype=self.values.dtype)

    def query(self, left: int, right: int) -> float:
        part = self.values[left:right]
        return float(part.sum() if self.reduce == "sum" else part.min())

    def scan_lower_bound(self, mass) -> torch.Tensor:
        cumsum = self.values.cumsum(0)
        return torch.searchsorted(cumsum, torch.as_tensor(mass, dtype=cumsum.dtype), right=True)


@pytest.fixture
def segment_trees(monkeypatch):
    """TorchRL's prioritized sampler, with the flat trees if its C++ extension is unusable."""
    from torchrl.data.replay_buffers.samplers import prioritized

    if prioritized.SumSegmentTreeFp32 is None:
        for reduce in ("Sum", "Min"):
            for bits, dtype in (("32", torch.float32), ("64", torch.float64)):
                tree = _tree_factory(reduce.lower(), dtype)
                monkeypatch.setattr(prioritized, f"{reduce}SegmentTreeFp{bits}", tree)


def _tree_factory(reduce: str, dtype: torch.dtype):
    return lambda size: _Tree(size, reduce, dtype)


@pytest.mark.parametrize("storage_ndim", [1, 2])
# TorchRL ravels a 2-D index with numpy, which warns about torch's __array__ under numpy 2.
@pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")
def test_td_error_updates_a_prioritized_buffer(storage_ndim: int, segment_trees) -> None:
    actor, qvalue = _networks()
    loss = MultiTaskSACLoss(actor, qvalue, num_tasks=NUM_TASKS)
    SoftUpdate(loss, tau=0.1)
    steps = 4
    # Collector layout [T, steps]; a 1-D storage takes it flattened, a 2-D one time-major.
    data = _multi_task_batch(torch.arange(NUM_TASKS).unsqueeze(-1).expand(NUM_TASKS, steps))
    rb = TensorDictPrioritizedReplayBuffer(
        alpha=1.0,
        beta=1.0,
        storage=LazyTensorStorage(NUM_TASKS * steps, ndim=storage_ndim),
        batch_size=8,
    )
    # A 2-D storage writes the [T, steps] batch time-major, as make_replay_buffer's does.
    rb.extend(data.reshape(-1) if storage_ndim == 1 else data)
    sample = rb.sample()
    assert sample.batch_size == (8,)
    loss(sample)
    td_error = sample["td_error"]
    assert td_error.shape == (8,) and not td_error.requires_grad and (td_error > 0).all()
    rb.update_tensordict_priority(sample)
    # Each sampled transition now has its TD error as priority (alpha=1, plus eps); a transition
    # drawn twice keeps one of its two errors.
    index = sample["index"]
    if storage_ndim == 2:
        index = index[:, 0] * NUM_TASKS + index[:, 1]  # the [time, task] storage, raveled
    state = rb.sampler.state_dict()  # the sampler's public state: its trees and epsilon
    tree = state["_sum_tree"]
    for k, i in enumerate(index.tolist()):
        candidates = td_error[index == i] + state["_eps"]
        assert torch.isclose(torch.as_tensor(tree[i]), candidates, rtol=1e-5, atol=1e-7).any(), k


def _multi_task_loss(**kwargs) -> MultiTaskSACLoss:
    actor, qvalue = _networks()
    torch.manual_seed(1)
    loss = MultiTaskSACLoss(actor, qvalue, num_tasks=NUM_TASKS, **kwargs)
    SoftUpdate(loss, tau=0.1)
    return loss


@pytest.mark.parametrize("mode", ["exclude", "non_tensor"])
def test_multi_task_reduction_none_gives_per_sample_losses(mode: str) -> None:
    task_id = torch.tensor([0, 0, 2, 2, 2, 0])
    batch = _multi_task_batch(task_id)
    per_sample = _multi_task_loss(reduction="none", scalar_output_mode=mode)
    mean = _multi_task_loss()
    torch.manual_seed(3)
    out = per_sample(batch.clone())
    torch.manual_seed(3)
    reduced = mean(batch.clone())
    assert out.batch_size == (BATCH,)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        assert out[key].shape == (BATCH,)
        weights = batch["priority_weight"]
        torch.testing.assert_close((out[key]).sum() / weights.sum(), reduced[key], msg=key)
    if mode == "exclude":
        assert set(out.keys()) == {"loss_actor", "loss_qvalue", "loss_alpha"}
    else:
        torch.testing.assert_close(out[ALPHA_PER_TASK], reduced[ALPHA_PER_TASK])
        assert out[ENTROPY_PER_TASK][1].isnan()


def test_multi_task_prioritized_weights_off_ignores_them() -> None:
    batch = _multi_task_batch(torch.tensor([0, 1, 2, 0, 1, 2]))
    outs = []
    for data, mode in ((batch, False), (batch.exclude("priority_weight"), "auto")):
        torch.manual_seed(3)
        outs.append(_multi_task_loss(use_prioritized_weights=mode)(data.clone()))
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        torch.testing.assert_close(outs[0][key], outs[1][key], **EXACT, msg=key)


def test_multi_task_skip_done_states_keeps_each_samples_alpha() -> None:
    from torchrl.objectives.sac import compute_rsample_log_prob

    gamma, alphas = 0.9, torch.tensor([0.1, 1.0, 10.0])
    batch = _multi_task_batch(torch.tensor([0, 1, 2, 0, 1, 2]))
    loss = _multi_task_loss(skip_done_states=True)
    loss.make_value_estimator(gamma=gamma)
    with torch.no_grad():
        loss.log_alpha.copy_(alphas.log())
    torch.manual_seed(3)
    target = loss._compute_target_v2(batch)

    # By hand: a' ~ π(·|s') on the rows whose s' is not done, a' = 0 and log π = 0 on the others.
    nxt = batch[keys.NEXT].copy()
    keep = ~nxt[keys.DONE].squeeze(-1)
    assert keep.tolist() == [False, True, True, True, True, False]
    torch.manual_seed(3)
    with torch.no_grad():
        with loss.actor_network_params.to_module(loss.actor_network):
            action, log_prob = compute_rsample_log_prob(loss.actor_network.get_dist(nxt[keep]))
        full_action = torch.zeros(BATCH, ACT_DIM).masked_scatter(keep.unsqueeze(-1), action)
        full_log_prob = torch.zeros(BATCH).masked_scatter(keep, log_prob)
        nxt[keys.ACTION] = full_action
        q = []
        for k in range(loss.num_qvalue_nets):
            with loss.target_qvalue_network_params[k].to_module(loss.qvalue_network):
                q.append(loss.qvalue_network(nxt.copy())[keys.STATE_ACTION_VALUE].squeeze(-1))
    soft_value = torch.stack(q).min(0)[0] - alphas[batch[keys.TASK_ID]] * full_log_prob
    not_terminated = (~nxt[keys.TERMINATED]).squeeze(-1).float()
    expected = nxt[keys.REWARD].squeeze(-1) + gamma * not_terminated * soft_value
    torch.testing.assert_close(target, expected)
