"""Tests for BatchedLinear and the multi-head MLP."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torch.func import functional_call, stack_module_state

from ptsl_torchrl.modules.heads import MultiHeadMLP
from ptsl_torchrl.modules.layers import BatchedLinear, make_mlp

T = 5
BATCH_SHAPES = [(), (7,), (T, 3)]
# torch's inductor itself trips this deprecation on some code paths (torch 2.13).
COMPILE_WARNING = "ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"


def _net(**overrides):
    kwargs = {"in_dim": 6, "hidden_dim": 16, "num_layers": 2, "out_dim": 3, "num_tasks": T}
    kwargs.update(overrides)
    torch.manual_seed(0)
    return MultiHeadMLP(**kwargs)


# ----------------------------------------------------------------------------- BatchedLinear
def test_batched_linear_matches_per_member_linears():
    torch.manual_seed(0)
    layer = BatchedLinear(3, 4, 5)
    with torch.no_grad():
        layer.bias.normal_()
    x_shared = torch.randn(2, 6, 4)
    x_member = torch.randn(2, 6, 3, 4)
    want_shared = torch.stack(
        [x_shared @ layer.weight[m] + layer.bias[m] for m in range(3)], dim=-2
    )
    want_member = torch.stack(
        [x_member[..., m, :] @ layer.weight[m] + layer.bias[m] for m in range(3)], dim=-2
    )
    torch.testing.assert_close(layer.forward_shared(x_shared), want_shared)
    torch.testing.assert_close(layer(x_member), want_member)


def test_batched_linear_init_is_xavier_per_member_with_zero_bias():
    torch.manual_seed(0)
    layer = BatchedLinear(8, 50, 300)
    bound = math.sqrt(6.0 / 350)
    assert layer.weight.abs().max() <= bound
    # Uniform(-b, b) has std b / sqrt(3): a per-member fan would be off by a factor ~sqrt(8).
    assert layer.weight.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.05)
    assert torch.count_nonzero(layer.bias) == 0
    assert BatchedLinear(2, 3, 4, bias=False).bias is None


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_batched_linear_rejects_bad_sizes(bad):
    with pytest.raises(ValueError, match="num_members must be a positive integer"):
        BatchedLinear(bad, 3, 4)


def test_make_mlp_layout():
    mlp = make_mlp(12, 50, 50, 2)
    assert [type(m) for m in mlp] == [nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear]
    assert sum(p.numel() for p in mlp.parameters()) == 5_750
    assert isinstance(make_mlp(3, 9, 2, 0), nn.Sequential) and len(make_mlp(3, 9, 2, 0)) == 1
    with pytest.raises(ValueError, match="num_hidden"):
        make_mlp(3, 9, 2, -1)


# ----------------------------------------------------------------------------- MultiHeadMLP
@pytest.mark.parametrize("batch_shape", BATCH_SHAPES)
def test_shapes(batch_shape):
    net = _net()
    out = net(torch.randn(*batch_shape, 6), torch.randint(T, batch_shape))
    assert out.shape == (*batch_shape, 3)


def test_matches_explicit_per_task_heads():
    net = _net()
    with torch.no_grad():
        net.heads.bias.normal_()
    x, task_id = torch.randn(20, 6), torch.randint(T, (20,))
    h = net.trunk(x)
    want = torch.stack(
        [h[b] @ net.heads.weight[task_id[b]] + net.heads.bias[task_id[b]] for b in range(20)]
    )
    torch.testing.assert_close(net(x, task_id), want)


def test_parameter_count_and_trunk_layout():
    net = MultiHeadMLP(in_dim=12, hidden_dim=400, num_layers=3, out_dim=8, num_tasks=10)
    trunk = 12 * 400 + 400 + 2 * (400 * 400 + 400)
    assert sum(p.numel() for p in net.trunk.parameters()) == trunk
    assert sum(p.numel() for p in net.parameters()) == trunk + 10 * (400 * 8 + 8)
    # Every hidden layer, the last one included, ends with a ReLU.
    assert isinstance(net.trunk[-1], nn.ReLU)
    flat = MultiHeadMLP(in_dim=12, hidden_dim=400, num_layers=0, out_dim=8, num_tasks=10)
    assert sum(p.numel() for p in flat.parameters()) == 10 * (12 * 8 + 8)


def test_batch_independence():
    net = _net()
    x, task_id = torch.randn(6, 6), torch.randint(T, (6,))
    x2, task_id2 = x.clone(), task_id.clone()
    x2[3] += 5.0
    task_id2[3] = (task_id[3] + 1) % T
    out, out2 = net(x, task_id), net(x2, task_id2)
    keep = torch.arange(6) != 3
    torch.testing.assert_close(out[keep], out2[keep])


def test_task_sensitivity_and_head_isolation():
    net = _net()
    x = torch.randn(1, 6).expand(T, 6)
    out = net(x, torch.arange(T))
    assert all(not torch.allclose(out[i], out[j]) for i in range(T) for j in range(i))
    # Only the heads of the tasks present in the batch receive gradient.
    net(torch.randn(4, 6), torch.tensor([1, 1, 3, 3])).sum().backward()
    per_head = net.heads.weight.grad.abs().sum(dim=(1, 2))
    assert (per_head[[1, 3]] > 0).all() and (per_head[[0, 2, 4]] == 0).all()


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_tasks"):
        _net(num_tasks=0)
    with pytest.raises(ValueError, match="num_layers"):
        _net(num_layers=-1)


def test_vmap_over_stacked_parameters():
    """The pattern TorchRL's SACLoss uses for twin critics: functional_call under vmap."""
    nets = [_net(), _net()]
    torch.manual_seed(1)
    for p in nets[1].parameters():
        p.data.normal_()
    params, buffers = stack_module_state(nets)
    x, task_id = torch.randn(9, 6), torch.randint(T, (9,))

    def call(p, b):
        return functional_call(nets[0], (p, b), (x, task_id))

    out = torch.vmap(call)(params, buffers)
    torch.testing.assert_close(out, torch.stack([n(x, task_id) for n in nets]))


@pytest.mark.slow
@pytest.mark.filterwarnings(COMPILE_WARNING)
def test_compile_matches_eager():
    net = _net()
    x, task_id = torch.randn(2, 8, 6), torch.randint(T, (2, 8))
    compiled = torch.compile(net, fullgraph=True)
    torch.testing.assert_close(compiled(x, task_id), net(x, task_id))


if __name__ == "__main__":
    pytest.main([__file__])


def _per_sample_task_layers(net: MultiHeadMLP, x: torch.Tensor, task_id: torch.Tensor):
    """The per-task hidden layers and heads, row by row with explicit weights."""
    h = net.trunk(x)
    rows = []
    for b in range(x.shape[0]):
        j = int(task_id[b])
        hb = h[b]
        for layer in net.task_hidden:
            hb = torch.relu(hb @ layer.weight[j] + layer.bias[j])
        rows.append(hb @ net.heads.weight[j] + net.heads.bias[j])
    return torch.stack(rows)


@pytest.mark.parametrize("grouped", [True, False])
def test_per_task_hidden_layers_match_a_per_sample_computation(grouped):
    torch.manual_seed(0)
    net = MultiHeadMLP(in_dim=6, hidden_dim=16, num_layers=2, out_dim=3, num_tasks=4, task_layers=2)
    task_id = torch.arange(4).repeat_interleave(5)
    if not grouped:
        task_id = task_id[torch.randperm(20)]
    x = torch.randn(20, 6, requires_grad=True)
    out = net(x, task_id)
    expected = _per_sample_task_layers(net, x, task_id)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)  # float32, other op order
    (g,) = torch.autograd.grad(out.square().sum(), x)
    (g_ref,) = torch.autograd.grad(expected.square().sum(), x)
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-5)


def test_mtrl_multi_head_variant_has_its_parameter_count():
    """mtrl's multi-head SAC (4 shared layers of 400, a per-task 400 -> 400 layer, per-task
    heads) on MT10 with the paper's 12-d state: 10.5 M parameters, counted the paper's way."""
    from torchrl.data import Bounded

    from ptsl_torchrl.models import make_actor_critic
    from ptsl_torchrl.params import count_parameters

    spec = Bounded(-1, 1, (4,))
    kwargs = {"arch": "mtmhsac", "num_tasks": 10, "observation_dim": 12, "action_spec": spec}
    actor, q = make_actor_critic(**kwargs, hidden_dim=400, num_layers=4, task_layers=2)
    assert count_parameters(actor, q, 10)["paper"] == 10_506_530
    actor, q = make_actor_critic(**kwargs, hidden_dim=400, num_layers=3)  # Meta-World+'s
    assert count_parameters(actor, q, 10)["paper"] == 1_684_530


def test_per_task_hidden_layers_need_a_trunk():
    with pytest.raises(ValueError, match="num_layers >= 1"):
        MultiHeadMLP(in_dim=6, hidden_dim=8, num_layers=0, out_dim=3, num_tasks=2, task_layers=2)


def test_layout_choice_while_a_cuda_graph_is_captured_is_right_for_any_ids(monkeypatch):
    """While a stream is captured, both paths run and the check picks, without a host read."""
    from ptsl_torchrl.modules import by_task_layout

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_current_stream_capturing", lambda: True)
    x = torch.arange(4.0)

    def pick(ids: torch.Tensor) -> torch.Tensor:
        return by_task_layout(ids, 2, lambda v: v + 1, lambda v: v - 1, (x,))

    torch.testing.assert_close(pick(torch.tensor([0, 0, 1, 1])), x + 1)  # grouped
    torch.testing.assert_close(pick(torch.tensor([1, 0, 0, 1])), x - 1)  # shuffled
