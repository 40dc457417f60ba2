"""Tests for the PTSL backbone and its per-task dispatch paths."""

from __future__ import annotations

import pytest
import torch
from fused_checks import (
    FORWARD_AD_WARNING,
    assert_identical,
    fused_and_autograd,
    python_and_compiled,
    record_applications,
)
from torch import nn
from torch.func import functional_call, stack_module_state

from ptsl_torchrl.modules import (
    PTSLBackbone,
    grouped_task_ids,
    is_task_grouped,
    ptsl_fused,
    set_task_dispatch,
    task_grouped,
    task_grouping_enabled,
)
from ptsl_torchrl.modules.ptsl import (
    TaskLinear,
    bucket_chunk_size,
    use_down_projection,
    use_up_projection,
)

T = 4
# Small sizes where the project-or-not rule keeps P^0_down (in_dim 40) like CARE's 100-d input.
DIMS = {"in_dim": 40, "out_dim": 3, "num_tasks": T, "hidden_dim": 16, "ptsl_dim": 6}
PATHS = ("grouped", "bucketed", "gather")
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


def _run(net: PTSLBackbone, x, task_id, path: str):
    net.task_dispatch = path
    return net(x, task_id)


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
@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("batch_shape", [(), (7,), (T, 3)])
def test_output_shapes(path, batch_shape):
    net = _net()
    x = torch.randn(*batch_shape, DIMS["in_dim"])
    if path == "grouped":
        # The grouped layout, read in row-major order: task-major for (T, 3), task 0 for ().
        n = x[..., 0].numel()
        task_id = grouped_task_ids(n, T).reshape(batch_shape)
    else:
        task_id = torch.randint(T, batch_shape)
    assert _run(net, x, task_id, path).shape == (*batch_shape, DIMS["out_dim"])


def test_init_equals_shared_trunk_exactly():
    net = _net(wake=False)
    x = torch.randn(9, DIMS["in_dim"])
    task_id = torch.randint(T, (9,))
    for path in ("bucketed", "gather"):
        torch.testing.assert_close(_run(net, x, task_id, path), net.shared_trunk(x), rtol=0, atol=0)


@pytest.mark.parametrize("path", ["bucketed", "gather"])
def test_task_sensitivity(path):
    net = _net()
    x = torch.randn(8, DIMS["in_dim"])
    task_id = torch.zeros(8, dtype=torch.long)
    other = task_id.clone()
    other[3] = 2
    a, b = _run(net, x, task_id, path), _run(net, x, other, path)
    assert not torch.allclose(a[3], b[3])
    torch.testing.assert_close(a[torch.arange(8) != 3], b[torch.arange(8) != 3])


@pytest.mark.parametrize("path", PATHS)
def test_batch_independence(path):
    net = _net()
    x = torch.randn(2 * T, DIMS["in_dim"])
    task_id = grouped_task_ids(2 * T, T) if path == "grouped" else torch.randint(T, (2 * T,))
    y = _run(net, x, task_id, path)
    x2 = x.clone()
    x2[5] = torch.randn(DIMS["in_dim"]) * 10
    y2 = _run(net, x2, task_id, path)
    keep = torch.arange(2 * T) != 5
    torch.testing.assert_close(y[keep], y2[keep])
    assert not torch.allclose(y[5], y2[5])


@pytest.mark.parametrize("residual", ["none", "sum", "learnable_sum", "learnable_projection"])
@pytest.mark.parametrize("batch_size", [1, 3, 8, 13, 40])
def test_paths_agree(residual, batch_size):
    net = _net(residual=residual).double()
    x = torch.randn(batch_size, DIMS["in_dim"], dtype=torch.float64)
    grouped = grouped_task_ids(batch_size, T)
    want = _run(net, x, grouped, "gather")
    torch.testing.assert_close(_run(net, x, grouped, "grouped"), want)
    torch.testing.assert_close(_run(net, x, grouped, "bucketed"), want)
    # Arbitrary, unbalanced and single-task id sets through the bucketed path.
    for task_id in (
        torch.randint(T, (batch_size,)),
        torch.full((batch_size,), T - 1),
        torch.arange(batch_size) % 2,
    ):
        torch.testing.assert_close(
            _run(net, x, task_id, "bucketed"), _run(net, x, task_id, "gather")
        )


def test_paths_agree_on_gradients():
    net = _net()
    x = torch.randn(12, DIMS["in_dim"])
    task_id = grouped_task_ids(12, T)
    grads = {}
    for path in PATHS:
        net.zero_grad()
        _run(net, x, task_id, path).square().sum().backward()
        grads[path] = {n: p.grad.clone() for n, p in net.named_parameters()}
    for path in ("grouped", "bucketed"):
        for name, g in grads[path].items():
            torch.testing.assert_close(g, grads["gather"][name], msg=name)


def test_bucket_chunks_are_bounded():
    # At most ceil(B / c) + T chunks of c rows: no (B, d_in, d_out) weight copy.
    from ptsl_torchrl.modules.ptsl import _bucket_plan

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
    for path, task_id in [
        ("grouped", grouped_task_ids(2 * T, T)),
        ("bucketed", torch.arange(8) % 3),
    ]:
        base.task_dispatch = path

        def call(p, b, x=x, task_id=task_id):
            return functional_call(base, (p, b), (x, task_id))

        out = torch.vmap(call, in_dims=(0, 0))(params, buffers)
        for i, net in enumerate(nets):
            torch.testing.assert_close(out[i], _run(net, x, task_id, "gather"))


# ----------------------------------------------------------------------------- fused grouped path
FUSED_LAYOUTS = {
    "care_like": {},  # P^0_down kept (in_dim 40), shared projections
    "raw_state": {"in_dim": 5},  # no P^0_down: TS^0 reads the input
    "independent": {"shared_projection": False},
    "wide_output": {"in_dim": 5, "out_dim": 40, "shared_projection": False, "num_layers": 1},
    "one_output": {"out_dim": 1},  # a critic
    "one_output_independent": {"out_dim": 1, "shared_projection": False},
}


def _took_fused_path(y: torch.Tensor) -> bool:
    """Whether the fused function is among the last few autograd nodes behind ``y``."""
    nodes, seen = [y.grad_fn], 0
    while nodes and seen < 8:
        node = nodes.pop(0)
        seen += 1
        if node is None:
            continue
        if type(node).__name__ == "_FusedGroupedPTSLBackward":
            return True
        nodes += [n for n, _ in node.next_functions]
    return False


def _fused_and_autograd(net, x, task_id, loss_fn):
    """Output and gradients (input and parameters) of the fused and the autograd path."""
    results = {}
    for fused in (True, False):
        net.fused = fused
        net.zero_grad()
        xg = x.detach().clone().requires_grad_(x.requires_grad)
        with task_grouped():
            y = net(xg, task_id)
        assert _took_fused_path(y) == fused
        loss_fn(y).backward()
        results[fused] = (
            y.detach(),
            None if xg.grad is None else xg.grad.clone(),
            {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None},
        )
    return results[True], results[False]


# Equal per-task counts (one block of tasks), unequal ones (two blocks: the first B mod T tasks
# have a row more), and the fewest rows the fused stack takes (one per task).
BATCHES = (3 * T, 3 * T + 2, T)


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("layout", sorted(FUSED_LAYOUTS))
def test_fused_matches_autograd(layout, batch):
    net = _net(**FUSED_LAYOUTS[layout]).double()
    x = torch.randn(batch, net.in_dim, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(batch, net.out_dim, dtype=torch.float64)
    got, want = _fused_and_autograd(
        net, x, grouped_task_ids(batch, T), lambda y: (y * weights).sum()
    )
    torch.testing.assert_close(got[0], want[0])
    torch.testing.assert_close(got[1], want[1])
    assert got[2].keys() == want[2].keys() == dict(net.named_parameters()).keys()
    for name in want[2]:
        torch.testing.assert_close(got[2][name], want[2][name], msg=name)


def test_fused_computes_only_the_gradients_asked_for():
    net = _net().double()
    x = torch.randn(2 * T, net.in_dim, dtype=torch.float64)
    task_id = grouped_task_ids(2 * T, T)
    # Input does not need a gradient (PTSL-only on the raw state): parameter grads still agree.
    got, want = _fused_and_autograd(net, x, task_id, lambda y: y.square().sum())
    assert got[1] is None and want[1] is None
    for name in want[2]:
        torch.testing.assert_close(got[2][name], want[2][name], msg=name)
    # Frozen parameters (SACLoss's actor loss through the critics): only the input gradient.
    net.requires_grad_(False)
    got, want = _fused_and_autograd(net, x.requires_grad_(), task_id, lambda y: y.square().sum())
    assert got[2] == want[2] == {}
    torch.testing.assert_close(got[1], want[1])


@pytest.mark.parametrize("batch", [2 * T, 2 * T + 3])
@pytest.mark.parametrize("route", ["direct", "torch"])
@pytest.mark.parametrize("out_dim", [3, 1])
@pytest.mark.parametrize("batched_input", [False, True])
def test_fused_under_vmap_matches_autograd(batched_input, out_dim, route, batch, monkeypatch):
    # SACLoss's twin critics: stacked parameters, shared (or per-critic) input. ``"torch"``:
    # through torch's generic autograd.Function handler, as where the direct route is missing.
    from ptsl_torchrl.modules import fused_function, ptsl_fused

    if route == "torch":
        monkeypatch.setattr(fused_function, "DIRECT_VMAP", False)
    ensembles = []
    forward = ptsl_fused._run

    def spy(x, *args):
        ensembles.append(x.shape[0])
        return forward(x, *args)

    monkeypatch.setattr(ptsl_fused, "_run", spy)
    nets = [_net(seed=s, out_dim=out_dim).double() for s in range(2)]
    params, buffers = stack_module_state(nets)
    base = _net(out_dim=out_dim).double()
    task_id = grouped_task_ids(batch, T)
    shape = (2, batch, DIMS["in_dim"]) if batched_input else (batch, DIMS["in_dim"])
    x = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    results = {}
    for fused in (True, False):
        base.fused = fused
        for p in params.values():
            p.grad = None
        x.grad = None

        def call(p, b, x):
            return functional_call(base, (p, b), (x, task_id))

        with task_grouped():
            out = torch.vmap(call, in_dims=(0, 0, 0 if batched_input else None))(params, buffers, x)
        out.square().sum().backward()
        results[fused] = (
            out.detach(),
            x.grad.clone(),
            {k: v.grad.clone() for k, v in params.items()},
        )
    assert ensembles == [2]  # one batched call over both critics, none per critic
    got, want = results[True], results[False]
    torch.testing.assert_close(got[0], want[0])
    torch.testing.assert_close(got[1], want[1])
    for name in want[2]:
        torch.testing.assert_close(got[2][name], want[2][name], msg=name)


def test_fused_under_vmap_applies_the_function_once_on_the_stacked_tensors(monkeypatch):
    # The direct route: no call of the function on the vmapped tensors (torch's handler makes
    # one, which re-enters through the rule), one on the unwrapped, stacked ones.
    from ptsl_torchrl.modules import ptsl_fused

    applied = record_applications(monkeypatch, ptsl_fused._FusedGroupedPTSL)
    nets = [_net(seed=s) for s in range(2)]
    params, buffers = stack_module_state(nets)
    x = torch.randn(2 * T, DIMS["in_dim"])
    task_id = grouped_task_ids(2 * T, T)

    def call(p, b):
        return functional_call(nets[0], (p, b), (x, task_id))

    with task_grouped():
        out = torch.vmap(call)(params, buffers)
    out.sum().backward()
    assert applied == [True]
    assert all(p.grad is not None for p in params.values())


@pytest.mark.parametrize("transforms", ["vmap_of_vmap", "grad_of_vmap", "vmap_of_grad"])
def test_fused_under_composed_transforms(transforms):
    # Nested vmaps fold into one ensemble axis; torch.func.grad above or below a vmap goes
    # through torch's handler at its own level and the direct route at the vmap's.
    nets = [_net(seed=s).double() for s in range(6)]
    base = _net().double()
    params, buffers = stack_module_state(nets)
    task_id = grouped_task_ids(2 * T, T)
    x = torch.randn(2 * T, DIMS["in_dim"], dtype=torch.float64)

    def one(p, b):
        return functional_call(base, (p, b), (x, task_id)).square().sum()

    def run() -> object:
        with task_grouped():
            if transforms == "vmap_of_vmap":
                p = {k: v.unflatten(0, (2, 3)) for k, v in params.items()}
                b = {k: v.unflatten(0, (2, 3)) for k, v in buffers.items()}
                return torch.vmap(torch.vmap(one))(p, b)
            if transforms == "grad_of_vmap":
                return torch.func.grad(lambda p: torch.vmap(one)(p, buffers).sum())(params)
            return torch.vmap(torch.func.grad(one))(params, buffers)

    got, want = fused_and_autograd(base, run)
    torch.testing.assert_close(got, want)


@FORWARD_AD_WARNING
@pytest.mark.parametrize("mode", ["func_jvp", "dual_tensors"])
def test_forward_mode_ad_takes_the_autograd_ops(mode):
    # The fused function has no jvp: forward-mode AD goes through the autograd path.
    import torch.autograd.forward_ad as fwd

    net = _net().double()
    x = torch.randn(2 * T, DIMS["in_dim"], dtype=torch.float64)
    tangent = torch.randn_like(x)
    task_id = grouped_task_ids(2 * T, T)

    def f(x):
        with task_grouped():
            return net(x, task_id)

    def run():
        if mode == "func_jvp":
            return torch.func.jvp(f, (x,), (tangent,))
        with fwd.dual_level():
            out = fwd.unpack_dual(f(fwd.make_dual(x, tangent)))
            return out.primal, out.tangent

    got, want = fused_and_autograd(net, run)
    torch.testing.assert_close(got, want)


def test_fused_under_vmap_with_parameters_stacked_on_another_axis():
    # The vmap rule moves each tensor's vmapped axis to the front, wherever it is.
    nets = [_net(seed=s).double() for s in range(2)]
    base = _net().double()
    names = [name for name, _ in base.named_parameters()]
    task_id = grouped_task_ids(2 * T, T)
    x = torch.randn(2 * T, DIMS["in_dim"], dtype=torch.float64)
    outputs = {}
    for axis in (0, 1):
        params = {
            name: torch.stack([dict(n.named_parameters())[name] for n in nets], dim=axis)
            .detach()
            .requires_grad_()
            for name in names
        }
        in_dims = ({name: axis if params[name].dim() > 1 else 0 for name in names}, None)

        def call(p, x):
            return functional_call(base, p, (x, task_id))

        with task_grouped():
            out = torch.vmap(call, in_dims=in_dims)(params, x)
        out.square().sum().backward()
        outputs[axis] = (
            out.detach(),
            {k: v.grad.movedim(in_dims[0][k], 0) for k, v in params.items()},
        )
    torch.testing.assert_close(outputs[1][0], outputs[0][0])
    for name in names:
        torch.testing.assert_close(outputs[1][1][name], outputs[0][1][name], msg=name)


@pytest.mark.parametrize("ensemble", [False, True])
def test_fused_without_grad_runs_the_stack_directly(ensemble, monkeypatch):
    # Acting and SACLoss's target values run with grad disabled: no autograd.Function there,
    # under vmap either (its rule runs the batched stack directly, with nothing to record).
    from ptsl_torchrl.modules import ptsl_fused

    applied = record_applications(monkeypatch, ptsl_fused._FusedGroupedPTSL)
    nets = [_net(seed=s) for s in range(2)]
    x = torch.randn(2 * T, DIMS["in_dim"])
    task_id = grouped_task_ids(2 * T, T)
    outputs = {}
    for fused in (True, False):
        for net in nets:
            net.fused = fused
        with torch.no_grad(), task_grouped():
            if ensemble:
                params, buffers = stack_module_state(nets)

                def call(p, b):
                    return functional_call(nets[0], (p, b), (x, task_id))

                outputs[fused] = torch.vmap(call)(params, buffers)
            else:
                outputs[fused] = nets[0](x, task_id)
    torch.testing.assert_close(outputs[True], outputs[False])
    assert not outputs[True].requires_grad
    assert applied == []


def test_fused_falls_back_where_it_does_not_apply():
    x = torch.randn(2 * T + 1, DIMS["in_dim"])
    with task_grouped():
        # Tasks without a row, a residual mode, fused switched off, another dispatch.
        for net, batch in [
            (_net(), T - 1),
            (_net(residual="sum"), 2 * T),
            (_net(fused=False), 2 * T),
        ]:
            y = net(x[:batch], grouped_task_ids(batch, T))
            assert not _took_fused_path(y)
    y = _run(_net(), x[: 2 * T], grouped_task_ids(2 * T, T), "gather")
    assert not _took_fused_path(y)


def test_fused_under_torch_func_grad(monkeypatch):
    # Functional gradients (torch.func.grad) go through the same backward.
    from ptsl_torchrl.modules import ptsl_fused

    calls = []
    forward = ptsl_fused._run
    monkeypatch.setattr(ptsl_fused, "_run", lambda *a: calls.append(1) or forward(*a))
    net = _net().double()
    x = torch.randn(2 * T, DIMS["in_dim"], dtype=torch.float64)
    task_id = grouped_task_ids(2 * T, T)
    params = {name: p.detach() for name, p in net.named_parameters()}

    def loss(p):
        with task_grouped():
            return functional_call(net, p, (x, task_id)).square().sum()

    grads = {}
    for fused in (True, False):
        net.fused = fused
        grads[fused] = torch.func.grad(loss)(params)
    assert len(calls) == 1  # the fused call, then the autograd ops
    for name in params:
        torch.testing.assert_close(grads[True][name], grads[False][name], msg=name)


def test_fused_is_once_differentiable():
    net = _net()
    x = torch.randn(2 * T, DIMS["in_dim"], requires_grad=True)
    with task_grouped():
        y = net(x, grouped_task_ids(2 * T, T))
    (grad,) = torch.autograd.grad(y.sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match=r"once_differentiable|does not require grad"):
        torch.autograd.grad(grad.sum(), x)


# ----------------------------------------------------------------------------- task features
# Layouts with P^0_down, where the features fold into per-task terms; the last has no up
# projection on layer 0 (its task branch outputs H features).
FOLD_LAYOUTS = {
    "care_like": {},
    "independent": {"shared_projection": False},
    "one_output": {"out_dim": 1},
    "no_first_up": {"hidden_dim": 4, "shared_projection": False},
}
FEATURES = 6  # d_z: the input's other 34 columns are per row


def _with_features(x, z, task_id, at):
    """The full input: ``z[task_id]`` inserted at column ``at`` of ``x``."""
    return torch.cat([x[..., :at], z[task_id], x[..., at:]], dim=-1)


def _fold_and_full(net, x, z, task_id, at, loss_fn, dispatch=None):
    """Output and gradients (x, z, parameters) through forward_with_task_features and forward."""
    results = {}
    for fold in (True, False):
        net.zero_grad()
        xg = x.detach().clone().requires_grad_()
        zg = z.detach().clone().requires_grad_()
        with task_grouped():
            if dispatch is not None:
                net.task_dispatch = dispatch
            if fold:
                y = net.forward_with_task_features(xg, zg, task_id, at=at)
            else:
                y = net(_with_features(xg, zg, task_id, at), task_id)
        loss_fn(y).backward()
        results[fold] = (
            y.detach(),
            xg.grad.clone(),
            zg.grad.clone(),
            {n: p.grad.clone() for n, p in net.named_parameters()},
        )
    return results[True], results[False]


def _assert_same(got, want):
    for a, b in zip(got[:3], want[:3], strict=True):
        torch.testing.assert_close(a, b)
    assert got[3].keys() == want[3].keys()
    for name in want[3]:
        torch.testing.assert_close(got[3][name], want[3][name], msg=name)


class _Inserted(nn.Module):
    """``net`` on ``x`` with ``z``'s rows inserted at ``at``, folded or copied (functional_call)."""

    def __init__(self, net, at, fold):
        super().__init__()
        self.net, self.at, self.fold = net, at, fold

    def forward(self, x, z, task_id):
        if self.fold:
            return self.net.forward_with_task_features(x, z, task_id, at=self.at)
        return self.net(_with_features(x, z, task_id, self.at), task_id)


@pytest.mark.parametrize("batch", [3 * T, 3 * T + 1])
@pytest.mark.parametrize("at", [0, 10, 34])
@pytest.mark.parametrize("layout", sorted(FOLD_LAYOUTS))
def test_task_features_fold_into_the_first_layer(layout, at, batch, fused_ptsl_task_at):
    """Per-task input columns given once per task: the network of the full input, exactly."""
    calls = fused_ptsl_task_at
    net = _net(**FOLD_LAYOUTS[layout]).double()
    x = torch.randn(batch, net.in_dim - FEATURES, dtype=torch.float64)
    z = torch.randn(T, FEATURES, dtype=torch.float64)
    weights = torch.randn(batch, net.out_dim, dtype=torch.float64)
    task_id = grouped_task_ids(batch, T)
    with task_grouped():
        assert net.folds_task_features(batch)
    got, want = _fold_and_full(net, x, z, task_id, at, lambda y: (y * weights).sum())
    assert calls == [at, None]  # folded, then the fused stack on the full input
    _assert_same(got, want)


@pytest.mark.parametrize("batch", [2 * T, 2 * T + 3])
@pytest.mark.parametrize("fused", [True, False])
def test_task_features_fold_under_vmap(fused, batch, fused_ptsl_task_at):
    """SACLoss's twin critics: stacked parameters and per-member features, one batched call
    (``fused=False``: the rows get their copies, under vmap too)."""
    calls = fused_ptsl_task_at
    nets = [_net(seed=s, out_dim=1).double() for s in range(2)]
    params, buffers = stack_module_state(nets)
    base = _net(out_dim=1, fused=fused).double()
    at = 20
    task_id = grouped_task_ids(batch, T)
    x = torch.randn(batch, base.in_dim - FEATURES, dtype=torch.float64, requires_grad=True)
    z = torch.randn(2, T, FEATURES, dtype=torch.float64, requires_grad=True)
    leaves = [x, z, *params.values()]
    results = {}
    for fold in (True, False):

        def call(p, b, z, fold=fold):
            state = {f"net.{k}": v for k, v in {**p, **b}.items()}
            return functional_call(_Inserted(base, at, fold), state, (x, z, task_id))

        with task_grouped():
            out = torch.vmap(call)(params, buffers, z)
        results[fold] = out, torch.autograd.grad(out.square().sum(), leaves)
    assert calls == ([at, None] if fused else [])
    torch.testing.assert_close(results[True][0], results[False][0])
    for got, want in zip(results[True][1], results[False][1], strict=True):
        torch.testing.assert_close(got, want)


def test_task_features_without_grad(fused_ptsl_task_at):
    calls = fused_ptsl_task_at
    net = _net()
    x, z = torch.randn(2 * T, net.in_dim - FEATURES), torch.randn(T, FEATURES)
    task_id = grouped_task_ids(2 * T, T)
    with torch.no_grad(), task_grouped():
        got = net.forward_with_task_features(x, z, task_id, at=3)
        want = net(_with_features(x, z, task_id, 3), task_id)
    torch.testing.assert_close(got, want)
    assert calls == [3, None]


@pytest.mark.parametrize(
    ("overrides", "batch", "dispatch"),
    [
        ({"in_dim": 7}, 2 * T, None),  # no P^0_down: TS^0 reads the input
        ({"fused": False}, 2 * T, None),
        ({"residual": "sum"}, 2 * T, None),
        ({}, T - 1, None),  # a task without a row
        ({}, 2 * T, "bucketed"),
        ({}, 2 * T, "gather"),
    ],
)
def test_task_features_elsewhere_copy_them_onto_the_rows(
    overrides, batch, dispatch, fused_ptsl_task_at
):
    calls = fused_ptsl_task_at
    net = _net(**overrides).double()
    if dispatch is not None:
        net.task_dispatch = dispatch
    x = torch.randn(batch, net.in_dim - FEATURES, dtype=torch.float64)
    z = torch.randn(T, FEATURES, dtype=torch.float64)
    task_id = grouped_task_ids(batch, T)
    with task_grouped():
        assert not net.folds_task_features(batch)
    got, want = _fold_and_full(net, x, z, task_id, 1, lambda y: y.square().sum(), dispatch)
    assert all(at is None for at in calls)
    _assert_same(got, want)


def test_task_features_reject_bad_input():
    net = _net()
    x, z = torch.randn(2 * T, net.in_dim - FEATURES), torch.randn(T, FEATURES)
    task_id = grouped_task_ids(2 * T, T)
    with pytest.raises(ValueError, match="task_features must be"):
        net.forward_with_task_features(x, z[:-1], task_id, at=0)
    with pytest.raises(ValueError, match="together they must make in_dim"):
        net.forward_with_task_features(x[:, 1:], z, task_id, at=0)
    with pytest.raises(ValueError, match="at must be an integer"):
        net.forward_with_task_features(x, z, task_id, at=x.shape[-1] + 1)
    with pytest.raises(ValueError, match="task_id must have the batch shape"):
        net.forward_with_task_features(x, z, task_id[:-1], at=0)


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
        ({"task_dispatch": "loop"}, "task_dispatch must be one of"),
        ({"ptsl_dim": 0}, "ptsl_dim"),
        ({"num_layers": 0}, "num_layers"),
        ({"shared_projection": "yes"}, "shared_projection"),
        ({"fused": 1}, "fused must be True or False"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PTSLBackbone(**(DIMS | kwargs))


def test_task_id_shape_must_match():
    net = _net()
    with pytest.raises(ValueError, match="batch shape"):
        net(torch.randn(4, DIMS["in_dim"]), torch.zeros(3, dtype=torch.long))


def test_grouped_batch_size_any():
    assert grouped_task_ids(7, 3).tolist() == [0, 0, 0, 1, 1, 2, 2]
    assert grouped_task_ids(2, 3).tolist() == [0, 1]
    assert is_task_grouped(grouped_task_ids(10, 4).reshape(2, 5), 4)
    assert not is_task_grouped(torch.tensor([1, 0]), 2)
    with pytest.raises(ValueError):
        grouped_task_ids(4, 0)


def test_task_grouped_context_and_auto_dispatch():
    net = _net()
    x = torch.randn(8, DIMS["in_dim"])
    wrong = torch.zeros(8, dtype=torch.long)  # not the grouped layout
    assert not task_grouping_enabled()
    with task_grouped():
        assert task_grouping_enabled()
        y_grouped = net(x, wrong)  # ids are trusted, so rows are treated as tasks 0,0,1,1,...
        with task_grouped(False):
            assert not task_grouping_enabled()
        assert task_grouping_enabled()
    assert not task_grouping_enabled()
    torch.testing.assert_close(y_grouped, _run(net, x, grouped_task_ids(8, T), "gather"))
    net.task_dispatch = "auto"
    torch.testing.assert_close(net(x, wrong), _run(net, x, wrong, "gather"))


def test_set_task_dispatch():
    model = nn.Sequential(_net(), _net())
    assert set_task_dispatch(model, "gather") == 2
    assert all(m.task_dispatch == "gather" for m in model)
    with pytest.raises(ValueError, match="task_dispatch must be one of"):
        set_task_dispatch(model, "fast")


@pytest.mark.slow
@pytest.mark.filterwarnings(COMPILE_WARNING)
@pytest.mark.parametrize("path", ["grouped", "bucketed"])
@pytest.mark.parametrize("residual", ["learnable_sum", "none"])
def test_compile_matches_eager(path, residual):
    # residual="none" on grouped batches runs the fused function in eager mode and the autograd
    # ops under compile.
    torch._dynamo.reset()
    net = _net(residual=residual)
    net.task_dispatch = "auto"
    compiled = torch.compile(net, fullgraph=True)
    x = torch.randn(2 * T, DIMS["in_dim"])
    task_id = grouped_task_ids(2 * T, T) if path == "grouped" else torch.randint(T, (2 * T,))
    with task_grouped(path == "grouped"):
        want = net(x, task_id)
        got = compiled(x, task_id)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


if __name__ == "__main__":
    pytest.main([__file__])


# ----------------------------------------------------------------------------- compiled bodies
def _outputs_and_grads(net, call, inputs, loss_weights):
    """``call(*inputs)`` and the gradients of a weighted sum w.r.t. the inputs and parameters."""
    with task_grouped():
        y = call(*inputs)
    leaves = [t for t in (*inputs, *net.parameters()) if t.requires_grad]
    grads = torch.autograd.grad((y * loss_weights).sum(), leaves) if leaves else ()
    return (y.detach(), *grads)


@pytest.mark.parametrize("needs", ["all", "no_input", "input_only"])
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("layout", sorted(FUSED_LAYOUTS))
def test_compiled_bodies_match_python(layout, batch, needs, compiled_bodies, monkeypatch):
    net = _net(**FUSED_LAYOUTS[layout]).double()
    x = torch.randn(batch, net.in_dim, dtype=torch.float64, requires_grad=needs != "no_input")
    net.requires_grad_(needs != "input_only")
    weights = torch.randn(batch, net.out_dim, dtype=torch.float64)
    task_id = grouped_task_ids(batch, T)
    got, want = python_and_compiled(
        monkeypatch,
        ptsl_fused,
        lambda: _outputs_and_grads(net, lambda x: net(x, task_id), [x], weights),
    )
    assert_identical(got, want)


@pytest.mark.parametrize("batch", [3 * T, 3 * T + 1])
@pytest.mark.parametrize("at", [0, 10, 34])
@pytest.mark.parametrize("layout", sorted(FOLD_LAYOUTS))
def test_compiled_bodies_match_python_with_task_features(
    layout, at, batch, compiled_bodies, monkeypatch
):
    net = _net(**FOLD_LAYOUTS[layout]).double()
    x = torch.randn(batch, net.in_dim - FEATURES, dtype=torch.float64, requires_grad=True)
    z = torch.randn(T, FEATURES, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(batch, net.out_dim, dtype=torch.float64)
    task_id = grouped_task_ids(batch, T)

    def call(x, z):
        return net.forward_with_task_features(x, z, task_id, at=at)

    got, want = python_and_compiled(
        monkeypatch, ptsl_fused, lambda: _outputs_and_grads(net, call, [x, z], weights)
    )
    assert_identical(got, want)


@pytest.mark.parametrize("fold", [False, True])
@pytest.mark.parametrize("batch", [2 * T, 2 * T + 3])
@pytest.mark.parametrize("out_dim", [1, 3])
def test_compiled_bodies_match_python_under_vmap(
    out_dim, batch, fold, compiled_bodies, monkeypatch
):
    # SACLoss's twin critics: the bodies run once on the stacked parameters (an ensemble axis).
    nets = [_net(seed=s, out_dim=out_dim).double() for s in range(2)]
    params, buffers = stack_module_state(nets)
    base = _net(out_dim=out_dim).double()
    task_id = grouped_task_ids(batch, T)
    width = base.in_dim - (FEATURES if fold else 0)
    x = torch.randn(batch, width, dtype=torch.float64, requires_grad=True)
    z = torch.randn(2, T, FEATURES, dtype=torch.float64, requires_grad=True)
    leaves = [x, *params.values()] + ([z] if fold else [])

    def call(p, b, z):
        if not fold:
            return functional_call(base, (p, b), (x, task_id))
        state = {f"net.{k}": v for k, v in {**p, **b}.items()}
        return functional_call(_Inserted(base, 20, fold), state, (x, z, task_id))

    def run():
        with task_grouped():
            out = torch.vmap(call)(params, buffers, z)
        return (out.detach(), *torch.autograd.grad(out.square().sum(), leaves))

    got, want = python_and_compiled(monkeypatch, ptsl_fused, run)
    assert_identical(got, want)


def test_compiled_bodies_without_grad(compiled_bodies, monkeypatch):
    net = _net()
    x = torch.randn(2 * T + 1, net.in_dim)
    task_id = grouped_task_ids(2 * T + 1, T)

    def run():
        with torch.no_grad(), task_grouped():
            return (net(x, task_id),)

    got, want = python_and_compiled(monkeypatch, ptsl_fused, run)
    assert_identical(got, want)


@pytest.mark.parametrize("forward_compiled", [True, False])
def test_a_backward_may_switch_bodies(forward_compiled, compiled_bodies):
    """Both forwards save the same tensors: the backward may run the other bodies."""
    from ptsl_torchrl.modules.native import use_native

    net = _net().double()
    x = torch.randn(2 * T + 1, net.in_dim, dtype=torch.float64, requires_grad=True)
    task_id = grouped_task_ids(2 * T + 1, T)
    grads = {}
    for switch in (False, True):
        with use_native(forward_compiled), task_grouped():
            y = net(x, task_id)
        with use_native(forward_compiled != switch):
            grads[switch] = torch.autograd.grad(y.square().sum(), [x, *net.parameters()])
    assert_identical(grads[True], grads[False])
