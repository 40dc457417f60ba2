"""Tests for the PTSL backbone and its two per-task paths (task-grouped and bucketed)."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, stack_module_state

from ptsl_torchrl.modules import PTSLBackbone, grouped_task_ids, is_task_grouped
from ptsl_torchrl.modules.ptsl import (
    TaskLinear,
    _bucket_plan,
    bucket_chunk_size,
    use_down_projection,
    use_up_projection,
)

T = 4
# Small sizes where the project-or-not rule keeps P^0_down (in_dim 40) like CARE's 100-d input.
DIMS = {"in_dim": 40, "out_dim": 3, "num_tasks": T, "hidden_dim": 16, "ptsl_dim": 6}
#: ``auto``: what ``forward`` picks from the ids; ``bucketed``: the general path, forced.
PATHS = ("auto", "bucketed")
COMPILE_WARNING = "ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"


def _net(seed: int = 0, wake: bool = True, **overrides) -> PTSLBackbone:
    """A backbone; ``wake`` gives the zero-initialised projections small random values."""
    torch.manual_seed(seed)
    net = PTSLBackbone(**(DIMS | overrides))
    if wake:
        with torch.no_grad():
            for proj in net.projections.values():
                proj.weight.normal_(0.0, 0.3)
            for ts in net.task_specific:
                ts.weight.mul_(0.3)
                ts.bias.normal_(0.0, 0.1)
            if net.residual_projection is not None:
                net.residual_projection.weight.normal_(0.0, 0.3)
    return net


def _run(net: PTSLBackbone, x, task_id, path: str = "auto"):
    """``net(x, task_id)``, or (``"bucketed"``) its general path whatever the ids."""
    if path == "auto":
        return net(x, task_id)
    h, ids = x.reshape(-1, x.shape[-1]), task_id.reshape(-1)
    return net._bucketed(h, ids).reshape(*task_id.shape, net.out_dim)


def _reference(net: PTSLBackbone, x, task_id):
    """The network computed per sample: each row multiplies its own task's gathered weights
    (``(B, d_in, d_out)``, as the authors' code does), written from the equations."""
    h, ids = x.reshape(-1, x.shape[-1]), task_id.reshape(-1)
    xd_prev = td_prev = None
    for i, (shared, ts) in enumerate(zip(net.shared, net.task_specific, strict=True)):
        down = net._projection(net._down_keys[i])
        up = net._projection(net._up_keys[i])
        xd = h if down is None else down(h)
        xin = xd if i == 0 or net.residual == "none" else net._mix(xd, xd_prev, td_prev)
        td = torch.bmm(xin[:, None, :], ts.weight[ids]).squeeze(1) + ts.bias[ids]
        y = shared(h) + (td if up is None else up(td))
        h = torch.relu(y) if i < net.num_layers else y
        xd_prev, td_prev = xd, td
    return h.reshape(*task_id.shape, net.out_dim)


def _count_paths(monkeypatch):
    """Calls of TaskLinear's grouped and bucketed products, by path."""
    calls = {"grouped": 0, "bucketed": 0}
    for path in calls:
        original = getattr(TaskLinear, f"forward_{path}")

        def spy(self, *args, _path=path, _original=original):
            calls[_path] += 1
            return _original(self, *args)

        monkeypatch.setattr(TaskLinear, f"forward_{path}", spy)
    return calls


# ----------------------------------------------------------------------------- structure
def test_paper_layout_care_ptsl():
    # CARE+PTSL actor (I=100, O=8): own P^0_down, shared P*, no up projection on the last layer.
    net = PTSLBackbone(in_dim=100, out_dim=8, num_tasks=10, hidden_dim=326, ptsl_dim=50)
    assert net._down_keys == ["down_0", "down", "down", "down"]
    assert net._up_keys == ["up", "up", "up", None]
    assert [tuple(ts.weight.shape) for ts in net.task_specific] == [(10, 50, 50)] * 3 + [
        (10, 50, 8)
    ]
    # Shared 248,746 + projections 37,600 + task-specific 80,580.
    assert sum(p.numel() for p in net.parameters()) == 366_926


def test_paper_layout_ptsl_only():
    # PTSL-only actor (I=12): TS^0 reads the raw state, no P^0_down.
    net = PTSLBackbone(in_dim=12, out_dim=8, num_tasks=10, hidden_dim=367, ptsl_dim=50)
    assert net._down_keys[0] is None
    assert net.task_specific[0].weight.shape == (10, 12, 50)
    assert sum(p.numel() for p in net.parameters()) == 376_107


def test_independent_projections_layout():
    net = PTSLBackbone(
        in_dim=100, out_dim=8, num_tasks=10, hidden_dim=326, ptsl_dim=50, shared_projection=False
    )
    assert net._down_keys == ["down_0", "down_1", "down_2", "down_3"]
    assert net._up_keys == ["up_0", "up_1", "up_2", None]


def test_projection_rule_matches_paper_formulas():
    # First layer: I·D + T(D² + D) vs T(I·D + D); last layer: D·O + T(D² + D) vs T(D·O + O).
    assert use_down_projection(100, 50, 10)  # 5000 + 25500 <= 50500
    assert not use_down_projection(12, 50, 10)  # 5000 + 25500 > 6500
    assert not use_up_projection(8, 50, 50, 10)  # 400 + 25500 > 4080
    assert use_down_projection(2, 1, 2)  # a tie (6 vs 6) projects


def test_init_follows_reference():
    net = _net(wake=False, residual="learnable_projection")
    for layer in net.shared:
        bound = (6.0 / (layer.in_features + layer.out_features)) ** 0.5
        assert layer.weight.abs().max() <= bound
        assert torch.count_nonzero(layer.bias) == 0
    for proj in [*net.projections.values(), net.residual_projection]:
        assert torch.count_nonzero(proj.weight) == 0
    big = TaskLinear(50, 32, 32)
    assert abs(big.weight.std().item() - 1.0) < 0.05
    assert torch.count_nonzero(big.bias) == 0


def test_reset_parameters_restores_init():
    net = _net(wake=True, residual="learnable_sum")
    with torch.no_grad():
        net.residual_weights.fill_(5.0)
    net.reset_parameters()
    assert all(torch.count_nonzero(p.weight) == 0 for p in net.projections.values())
    assert torch.allclose(net.residual_weights, torch.full((3,), 1 / 3))


# ----------------------------------------------------------------------------- forward
@pytest.mark.parametrize("grouped", [True, False])
@pytest.mark.parametrize("batch_shape", [(), (7,), (T, 3)])
def test_output_shapes(grouped, batch_shape):
    net = _net()
    x = torch.randn(*batch_shape, DIMS["in_dim"])
    n = x[..., 0].numel()
    # Read in row-major order: task-major for (T, 3).
    task_id = grouped_task_ids(n, T) if grouped else torch.randint(T, (n,))
    task_id = task_id.reshape(batch_shape)
    assert net(x, task_id).shape == (*batch_shape, DIMS["out_dim"])


def test_init_equals_shared_trunk():
    # At init the projections are zero, so the task branches add zeros to the trunk's values.
    # A float32 rounding tolerance (not exact equality) keeps the test independent of how the
    # two computations group their matmul sums.
    net = _net(wake=False)
    x = torch.randn(2 * T, DIMS["in_dim"])
    want = net.shared_trunk(x)
    atol = 1e-6 * want.abs().max().item()
    for task_id in (grouped_task_ids(2 * T, T), torch.randint(T, (2 * T,))):
        for path in PATHS:
            torch.testing.assert_close(_run(net, x, task_id, path), want, rtol=0, atol=atol)


def test_task_sensitivity():
    net = _net()
    x = torch.randn(8, DIMS["in_dim"])
    task_id = torch.zeros(8, dtype=torch.long)
    other = task_id.clone()
    other[3] = 2
    a, b = net(x, task_id), net(x, other)
    assert not torch.allclose(a[3], b[3])
    torch.testing.assert_close(a[torch.arange(8) != 3], b[torch.arange(8) != 3])


@pytest.mark.parametrize("grouped", [True, False])
def test_batch_independence(grouped):
    net = _net()
    x = torch.randn(2 * T, DIMS["in_dim"])
    task_id = grouped_task_ids(2 * T, T) if grouped else torch.randint(T, (2 * T,))
    y = net(x, task_id)
    x2 = x.clone()
    x2[5] = torch.randn(DIMS["in_dim"]) * 10
    y2 = net(x2, task_id)
    keep = torch.arange(2 * T) != 5
    torch.testing.assert_close(y[keep], y2[keep])
    assert not torch.allclose(y[5], y2[5])


def test_the_path_is_read_from_the_ids(monkeypatch):
    calls = _count_paths(monkeypatch)
    net = _net()
    layers = len(net.task_specific)
    x = torch.randn(3 * T, DIMS["in_dim"])
    grouped = grouped_task_ids(3 * T, T)
    net(x, grouped)
    assert calls == {"grouped": layers, "bucketed": 0}
    # Shuffled, unequal counts, a row count T does not divide: the general path.
    for task_id in (grouped.flip(0), torch.zeros(3 * T, dtype=torch.long)):
        net(x, task_id)
    net(x[:-1], grouped[:-1])
    assert calls == {"grouped": layers, "bucketed": 3 * layers}
    net(x.view(T, 3, -1), grouped.view(T, 3))  # grouped in row-major order
    assert calls["grouped"] == 2 * layers


@pytest.mark.parametrize("residual", ["none", "sum", "learnable_sum", "learnable_projection"])
@pytest.mark.parametrize("batch_size", [1, 3, 8, 13, 40])
def test_paths_match_the_per_sample_computation(residual, batch_size):
    net = _net(residual=residual).double()
    x = torch.randn(batch_size, DIMS["in_dim"], dtype=torch.float64)
    grouped = grouped_task_ids(batch_size, T)
    for path in PATHS:
        torch.testing.assert_close(_run(net, x, grouped, path), _reference(net, x, grouped))
    # Arbitrary, unbalanced and single-task id sets.
    for task_id in (
        torch.randint(T, (batch_size,)),
        torch.full((batch_size,), T - 1),
        torch.arange(batch_size) % 2,
    ):
        torch.testing.assert_close(net(x, task_id), _reference(net, x, task_id))


@pytest.mark.parametrize("residual", ["none", "learnable_projection"])
@pytest.mark.parametrize("grouped", [True, False])
def test_paths_match_the_per_sample_gradients(residual, grouped):
    """float32, both paths: values and every gradient (input and parameters)."""
    net = _net(residual=residual)
    x = torch.randn(4 * T, DIMS["in_dim"])
    task_id = grouped_task_ids(4 * T, T)
    if not grouped:
        task_id = task_id[torch.randperm(4 * T)]
    weights = torch.randn(4 * T, DIMS["out_dim"])
    results = {}
    for path in ("reference", *PATHS):
        xg = x.clone().requires_grad_()
        y = _reference(net, xg, task_id) if path == "reference" else _run(net, xg, task_id, path)
        leaves = [xg, *net.parameters()]
        results[path] = (y.detach(), torch.autograd.grad((y * weights).sum(), leaves))
    want_y, want_grads = results["reference"]
    for path in PATHS:
        got_y, got_grads = results[path]
        torch.testing.assert_close(got_y, want_y)
        for got, want in zip(got_grads, want_grads, strict=True):
            torch.testing.assert_close(got, want)


def test_shuffled_batch_gets_the_per_sample_values():
    # A task-balanced batch of 260 rows with its rows shuffled is not task-grouped: it must not
    # be run as if it were (the values of a declared-grouped shuffled batch were off by up to
    # 7e-3 in Q before the layout was read from the ids).
    net = _net()
    x = torch.randn(260, DIMS["in_dim"])
    task_id = grouped_task_ids(260, T)[torch.randperm(260)]
    torch.testing.assert_close(net(x, task_id), _reference(net, x, task_id))


def test_task_linear_alone():
    layer = TaskLinear(T, 5, 3)
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(4 * T, 5)
    for task_id in (grouped_task_ids(4 * T, T), torch.randint(T, (4 * T,))):
        want = torch.bmm(x[:, None], layer.weight[task_id]).squeeze(1) + layer.bias[task_id]
        torch.testing.assert_close(layer(x, task_id), want)


def test_bucket_chunks_are_bounded():
    # At most ceil(B / c) + T chunks of c rows: no (B, d_in, d_out) weight copy.
    for batch, tasks in [(1280, 10), (1280, 50), (7, 10)]:
        slot, source, chunk_task, chunk = _bucket_plan(torch.randint(tasks, (batch,)), tasks)
        assert chunk == bucket_chunk_size(batch, tasks)
        assert chunk_task.numel() <= -(-batch // chunk) + tasks
        assert source.numel() == chunk_task.numel() * chunk
        assert slot.unique().numel() == batch  # every row has its own slot


def test_vmap_over_stacked_parameters():
    # SACLoss runs its twin critics like this: parameters stacked, data shared.
    nets = [_net(seed=s) for s in range(2)]
    params, buffers = stack_module_state(nets)
    base = _net()
    x = torch.randn(2 * T, DIMS["in_dim"])
    for task_id in (grouped_task_ids(2 * T, T), torch.arange(8) % 3):

        def call(p, b, x=x, task_id=task_id):
            return functional_call(base, (p, b), (x, task_id))

        out = torch.vmap(call, in_dims=(0, 0))(params, buffers)
        for i, net in enumerate(nets):
            torch.testing.assert_close(out[i], _reference(net, x, task_id))


# ----------------------------------------------------------------------------- gradient flow
def _grad_norms(net: PTSLBackbone, steps: int, lr: float = 1e-2) -> list[dict[str, float]]:
    """Per-parameter |grad| max at each of ``steps`` Adam steps on a regression loss."""
    torch.manual_seed(1)
    x = torch.randn(32, net.in_dim)
    task_id = torch.randint(net.num_tasks, (32,))
    target = torch.randn(32, net.out_dim)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    history = []
    for _ in range(steps):
        opt.zero_grad()
        (net(x, task_id) - target).square().mean().backward()
        history.append({n: p.grad.abs().max().item() for n, p in net.named_parameters()})
        opt.step()
    return history


def _task_parts(names):
    return [n for n in names if not n.startswith("shared.")]


def test_gradient_flow_shared_projection():
    net = _net(wake=False)
    history = _grad_norms(net, steps=4)
    first = history[0]
    live = {n for n in _task_parts(first) if first[n] > 0}
    # Step 0: only P*_down (through the last layer, which has no up projection) and the last
    # layer's task biases.
    assert live == {"projections.down.weight", f"task_specific.{net.num_layers}.bias"}
    # Within a few steps every part is trainable.
    for name in _task_parts(first):
        assert max(h[name] for h in history) > 0, name


def test_gradient_flow_independent_projections_hidden_branches_dead():
    net = _net(wake=False, shared_projection=False)
    history = _grad_norms(net, steps=6)
    last = net.num_layers
    for name in _task_parts(history[0]):
        alive = max(h[name] for h in history) > 0
        owner = int(name.split(".")[1].split("_")[-1])  # layer index of a TS / projection
        # Only the last layer's own down projection and task weights/biases ever learn.
        assert alive == (owner == last), name


def test_gradient_flow_project_residual_only_output_bias():
    net = _net(wake=False, residual="learnable_projection")
    history = _grad_norms(net, steps=6)
    alive = {n for n in _task_parts(history[0]) if max(h[n] for h in history) > 0}
    assert alive == {f"task_specific.{net.num_layers}.bias"}


@pytest.mark.parametrize("residual", ["sum", "learnable_sum"])
def test_gradient_flow_sum_residuals_train_everything(residual):
    net = _net(wake=False, residual=residual)
    history = _grad_norms(net, steps=5)
    for name in _task_parts(history[0]):
        assert max(h[name] for h in history) > 0, name


# ----------------------------------------------------------------------------- options, errors
def test_paper_two_term_residual():
    net = _net(residual="learnable_projection", residual_previous_projection=False)
    assert net.residual_projection.weight.shape == (DIMS["ptsl_dim"], 2 * DIMS["ptsl_dim"])
    net = _net(residual="learnable_sum", residual_previous_projection=False)
    assert torch.allclose(net.residual_weights, torch.full((2,), 0.5))
    # Without P^0_down (raw 12-d state) only the paper's two-term form is possible.
    PTSLBackbone(
        in_dim=12,
        out_dim=8,
        num_tasks=10,
        hidden_dim=32,
        ptsl_dim=50,
        residual="sum",
        residual_previous_projection=False,
    )
    with pytest.raises(ValueError, match="no down projection"):
        PTSLBackbone(in_dim=12, out_dim=8, num_tasks=10, hidden_dim=32, ptsl_dim=50, residual="sum")


def test_residual_needs_hidden_up_projections():
    with pytest.raises(ValueError, match="down and up projections"):
        _net(residual="sum", shared_projection=False, hidden_dim=2, ptsl_dim=6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"residual": "linear"}, "residual must be one of"),
        ({"ptsl_dim": 0}, "ptsl_dim"),
        ({"num_layers": 0}, "num_layers"),
        ({"shared_projection": "yes"}, "shared_projection"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PTSLBackbone(**(DIMS | kwargs))


def test_task_id_shape_must_match():
    net = _net()
    with pytest.raises(ValueError, match="batch shape"):
        net(torch.randn(4, DIMS["in_dim"]), torch.zeros(3, dtype=torch.long))


def test_grouped_layout_check():
    assert grouped_task_ids(7, 3).tolist() == [0, 0, 0, 1, 1, 2, 2]
    assert grouped_task_ids(2, 3).tolist() == [0, 1]
    assert bool(is_task_grouped(grouped_task_ids(10, 5).reshape(2, 5), 5))
    assert not bool(is_task_grouped(torch.tensor([1, 0]), 2))
    assert is_task_grouped(grouped_task_ids(7, 3), 3) is None  # unequal counts: never grouped
    assert is_task_grouped(torch.zeros(0, dtype=torch.long), 3) is None
    with pytest.raises(ValueError):
        grouped_task_ids(4, 0)


@pytest.mark.slow
@pytest.mark.filterwarnings(COMPILE_WARNING)
@pytest.mark.parametrize("residual", ["learnable_sum", "none"])
def test_compile_matches_eager(residual):
    torch._dynamo.reset()
    net = _net(residual=residual)
    compiled = torch.compile(net, fullgraph=True)
    x = torch.randn(2 * T, DIMS["in_dim"])
    grouped = grouped_task_ids(2 * T, T)
    # One graph for both layouts: the check is in it (torch.cond).
    for task_id in (grouped, grouped[torch.randperm(2 * T)], torch.randint(T, (2 * T,))):
        torch.testing.assert_close(compiled(x, task_id), net(x, task_id), rtol=1e-5, atol=1e-5)
