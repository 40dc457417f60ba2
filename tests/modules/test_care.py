"""Tests for the CARE mixture-of-encoders and its language task encoder."""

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
from torch.func import functional_call, stack_module_state

from ptsl_torchrl.modules import (
    care_fused,
    grouped_task_ids,
    native,
    set_task_dispatch,
    task_grouped,
)
from ptsl_torchrl.modules.care import CAREEncoder
from ptsl_torchrl.modules.task_embeddings import load_task_embeddings, metaworld_task_names

T = 10
OBS = 12
BATCH_SHAPES = [(), (7,), (T, 3)]
# torch's inductor itself trips this deprecation on some code paths (torch 2.13).
COMPILE_WARNING = "ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"


def _count(module):
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(scope="module")
def mt10_embeddings():
    return load_task_embeddings(metaworld_task_names("MT10"))


def _encoder(embeddings, **overrides):
    torch.manual_seed(0)
    return CAREEncoder(obs_dim=OBS, task_embeddings=embeddings, **overrides)


def _inputs(batch_shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*batch_shape, OBS, generator=g), torch.randint(T, batch_shape, generator=g)


def test_paper_parameter_counts():
    # The paper's parameter count: one encoder copy is 4 experts (12,800) + attention (5,304),
    # the task encoder (89,600 with the authors' 768-d vectors) is not part of it.
    enc = _encoder(torch.randn(T, 768))
    assert _count(enc) - _count(enc.task_encoder) == 18_104
    assert _count(enc.expert_in) + _count(enc.expert_out) == 12_800
    assert _count(enc.attention) == 5_304
    assert _count(enc.task_encoder) == 89_600
    assert enc.out_features == 100
    # The packaged 384-d vectors only change the (uncounted) first projection.
    assert _count(_encoder(torch.randn(T, 384)).task_encoder) == 89_600 - 384 * 100


def test_embeddings_are_a_frozen_buffer(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    names = [n for n, _ in enc.named_parameters()]
    assert not any("embeddings" in n for n in names)
    assert "task_encoder.embeddings" in dict(enc.named_buffers())
    torch.testing.assert_close(enc.task_encoder.embeddings, mt10_embeddings)
    assert enc.task_encoder.embeddings.data_ptr() != mt10_embeddings.data_ptr()
    assert enc.num_tasks == T


@pytest.mark.parametrize("batch_shape", BATCH_SHAPES)
def test_shapes(mt10_embeddings, batch_shape):
    enc = _encoder(mt10_embeddings)
    obs, task_id = _inputs(batch_shape)
    assert enc(obs, task_id).shape == (*batch_shape, 100)
    assert enc.expert_weights(task_id).shape == (*batch_shape, 4)


def test_matches_explicit_mixture(mt10_embeddings):
    """Compare with a per-sample, per-expert loop written from the CAREEncoder equations."""
    enc = _encoder(mt10_embeddings)
    with torch.no_grad():
        for p in (enc.expert_in.bias, enc.expert_out.bias):
            p.normal_()
    obs, task_id = _inputs((6,))
    te = enc.task_encoder
    rows = []
    for b in range(6):
        z = te.mlp(te.projection(mt10_embeddings[task_id[b]]))
        w = torch.softmax(enc.attention(z), dim=-1)
        experts = [
            torch.relu(obs[b] @ enc.expert_in.weight[k] + enc.expert_in.bias[k])
            @ enc.expert_out.weight[k]
            + enc.expert_out.bias[k]
            for k in range(4)
        ]
        rows.append(torch.cat([sum(w[k] * experts[k] for k in range(4)), z]))
    torch.testing.assert_close(enc(obs, task_id), torch.stack(rows))
    weights = enc.expert_weights(task_id)
    torch.testing.assert_close(weights.sum(-1), torch.ones(6))
    assert (weights > 0).all()


def test_init_follows_reference(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    for name, p in enc.named_parameters():
        if name.endswith("bias"):
            assert torch.count_nonzero(p) == 0, name
        else:
            assert p.abs().max() > 0, name


def test_batch_independence(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    obs, task_id = _inputs((6,))
    obs2, task_id2 = obs.clone(), task_id.clone()
    obs2[2] += 3.0
    task_id2[2] = (task_id[2] + 1) % T
    keep = torch.arange(6) != 2
    torch.testing.assert_close(enc(obs, task_id)[keep], enc(obs2, task_id2)[keep])


def test_task_sensitivity(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    obs = torch.randn(1, OBS).expand(T, OBS)
    out = enc(obs, torch.arange(T))
    mixture, z = out[:, :50], out[:, 50:]
    for i in range(T):
        for j in range(i):
            assert not torch.allclose(z[i], z[j])
            assert not torch.allclose(mixture[i], mixture[j])


def _grad_norms(enc, loss):
    enc.zero_grad()
    loss.backward()
    return {
        name: sum(p.grad.abs().sum().item() for p in mod.parameters() if p.grad is not None)
        for name, mod in [
            ("task_encoder", enc.task_encoder),
            ("attention", enc.attention),
            ("experts", enc.expert_out),
        ]
    }


def test_detach_choices(mt10_embeddings):
    obs, task_id = _inputs((8,))

    # Default (reference critic): the mixture alone back-propagates into the task encoder,
    # through the attention weights.
    enc = _encoder(mt10_embeddings)
    grads = _grad_norms(enc, enc(obs, task_id)[..., :50].pow(2).sum())
    assert grads["task_encoder"] > 0 and grads["attention"] > 0 and grads["experts"] > 0

    # The attention reads z detached: only the concatenated z reaches the task encoder.
    enc = _encoder(mt10_embeddings, detach_task_encoding_in_attention=True)
    grads = _grad_norms(enc, enc(obs, task_id)[..., :50].pow(2).sum())
    assert grads["task_encoder"] == 0 and grads["attention"] > 0
    grads = _grad_norms(enc, enc(obs, task_id)[..., 50:].pow(2).sum())
    assert grads["task_encoder"] > 0

    # Reference actor: neither the encoding nor z carries gradient.
    enc = _encoder(mt10_embeddings, detach_task_encoding=True, detach_state_encoding=True)
    out = enc(obs, task_id)
    assert not out.requires_grad
    enc_default = _encoder(mt10_embeddings)
    torch.testing.assert_close(out, enc_default(obs, task_id).detach())


# 40: equal blocks of 4; 23: T does not divide (the first 3 tasks have 3 rows, the others 2).
@pytest.mark.parametrize("batch", [40, 23])
@pytest.mark.parametrize(
    "detach",
    [
        {},
        {"detach_task_encoding_in_attention": True},
        {"detach_task_encoding": True},
        {"detach_state_encoding": True},
    ],
    ids=["none", "attention", "task", "state"],
)
def test_grouped_rows_match_the_gather(mt10_embeddings, batch, detach):
    """The grouped path (task rows broadcast over blocks) against the id gather: values, grads."""
    results = {}
    for dispatch in ("gather", "grouped", "auto"):
        enc = _encoder(mt10_embeddings, **detach)
        assert set_task_dispatch(enc, dispatch) == 1
        obs = torch.randn(batch, OBS, generator=torch.Generator().manual_seed(3))
        with task_grouped():
            out = enc(obs, grouped_task_ids(batch, T))
        # Weight e and z differently, so that each part's gradient path is checked.
        (out.pow(2) * torch.linspace(0.5, 1.5, out.shape[-1])).sum().backward()
        results[dispatch] = (out, [p.grad for p in enc.parameters()])
    for dispatch in ("grouped", "auto"):
        torch.testing.assert_close(results[dispatch][0], results["gather"][0])
        for got, want in zip(results[dispatch][1], results["gather"][1], strict=True):
            # A part cut off by a detach gets no gradient (None) or, through the gather's
            # shared row table, an exact zero: the same for the optimiser.
            if got is None or want is None:
                assert all(g is None or not g.any() for g in (got, want))
            else:
                torch.testing.assert_close(got, want)


def _twin_encoders(embeddings, obs, task_id):
    """Two differently initialised encoders and a vmapped call over their stacked parameters."""
    encs = [_encoder(embeddings), _encoder(embeddings)]
    torch.manual_seed(1)
    for p in encs[1].parameters():
        p.data.normal_(std=0.3)
    params, buffers = stack_module_state(encs)

    def call(p, b):
        return functional_call(encs[0], (p, b), (obs, task_id))

    return encs, lambda: torch.vmap(call)(params, buffers)


def test_grouped_path_under_vmap_and_batch_shapes(mt10_embeddings):
    """Grouped ids with a (T, P) batch shape and under SACLoss's vmap give the gather's values."""
    obs = torch.randn(T, 3, OBS, generator=torch.Generator().manual_seed(4))
    task_id = grouped_task_ids(3 * T, T).view(T, 3)
    encs, vmapped = _twin_encoders(mt10_embeddings, obs, task_id)
    want = torch.stack([e(obs, task_id) for e in encs])  # outside task_grouped: the gather
    with task_grouped():
        torch.testing.assert_close(vmapped(), want)
        torch.testing.assert_close(encs[1](obs, task_id), want[1])


def test_grouped_dispatch_is_only_taken_inside_task_grouped(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    obs, task_id = _inputs((20,))  # random ids: only the gather is right
    expected = torch.stack([enc(obs[i : i + 1], task_id[i : i + 1])[0] for i in range(20)])
    torch.testing.assert_close(enc(obs, task_id), expected)
    with pytest.raises(ValueError, match="task_dispatch"):
        _encoder(mt10_embeddings, task_dispatch="sorted")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"obs_dim": 0}, "obs_dim"),
        ({"num_experts": 0}, "num_experts"),
        ({"task_embeddings": torch.randn(384)}, "2-D tensor"),
        ({"task_embeddings": torch.zeros(4, 3, dtype=torch.long)}, "floating-point"),
    ],
)
def test_rejects_bad_arguments(kwargs, match):
    full = {"obs_dim": OBS, "task_embeddings": torch.randn(T, 8)}
    full.update(kwargs)
    with pytest.raises(ValueError, match=match):
        CAREEncoder(**full)


def test_vmap_over_stacked_parameters(mt10_embeddings):
    """The pattern TorchRL's SACLoss uses for twin critics: functional_call under vmap."""
    obs, task_id = _inputs((T, 3))
    encs, vmapped = _twin_encoders(mt10_embeddings, obs, task_id)
    torch.testing.assert_close(vmapped(), torch.stack([e(obs, task_id) for e in encs]))


@pytest.mark.slow
@pytest.mark.filterwarnings(COMPILE_WARNING)
def test_compile_matches_eager(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    obs, task_id = _inputs((T, 3))
    compiled = torch.compile(enc, fullgraph=True)
    torch.testing.assert_close(compiled(obs, task_id), enc(obs, task_id))


if __name__ == "__main__":
    pytest.main([__file__])


DETACH_OPTIONS = {
    "none": {},
    "attention": {"detach_task_encoding_in_attention": True},
    "task": {"detach_task_encoding": True},
    "state": {"detach_state_encoding": True},
    "both": {"detach_task_encoding": True, "detach_state_encoding": True},  # the authors' actor
}


def _random_encoder(embeddings, seed, **detach):
    """A float64 encoder with every tensor random (biases too: zero ones hide gradient terms)."""
    enc = _encoder(embeddings.double(), **detach).double()
    torch.manual_seed(seed)
    for p in enc.parameters():
        p.data.normal_(std=0.3)
    return enc


def _count_fused_calls(monkeypatch):
    from ptsl_torchrl.modules import care_fused

    calls = []
    forward = care_fused._run
    monkeypatch.setattr(care_fused, "_run", lambda *a: calls.append(1) or forward(*a))
    return calls


# Equal per-task counts, unequal ones (the first B mod T tasks have a row more: the autograd
# ops gather by id), and one row per task.
BATCHES = (4 * T, 4 * T + 3, T)


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("detach", list(DETACH_OPTIONS))
def test_fused_matches_autograd(mt10_embeddings, monkeypatch, detach, batch):
    """The fused function against the encoder's autograd ops: output, parameter and state grads."""
    calls = _count_fused_calls(monkeypatch)
    enc = _random_encoder(mt10_embeddings, 5, **DETACH_OPTIONS[detach])
    obs = torch.randn(batch, OBS, dtype=torch.float64, requires_grad=True)
    task_id = grouped_task_ids(batch, T)
    weights = torch.linspace(0.5, 1.5, enc.out_features, dtype=torch.float64)
    results = {}
    for fused in (True, False):
        enc.fused = fused
        with task_grouped():
            out = enc(obs, task_id)
        inputs = [obs, *enc.parameters()]
        if out.requires_grad:
            loss = (out.pow(2) * weights).sum()
            grads = torch.autograd.grad(loss, inputs, allow_unused=True)
        else:  # fully detached: nothing reaches the inputs, on either path
            grads = (None,) * len(inputs)
        results[fused] = out, grads
    assert len(calls) == 1
    torch.testing.assert_close(results[True][0], results[False][0])
    assert results[True][0].requires_grad == results[False][0].requires_grad
    names = ["observation"] + [n for n, _ in enc.named_parameters()]
    for name, got, want in zip(names, results[True][1], results[False][1], strict=True):
        if got is None or want is None:
            # Cut off by the detach: none, or an exact zero (through the gather's shared row
            # table on unequal counts), the same for the optimiser.
            assert all(g is None or not g.any() for g in (got, want)), name
        else:
            torch.testing.assert_close(got, want, msg=name)


@pytest.mark.parametrize("batch_shape", [(T, 3), (3 * T + 4,)], ids=["equal", "unequal"])
@pytest.mark.parametrize("detach", ["none", "state", "both"])
def test_fused_matches_autograd_under_vmap(mt10_embeddings, monkeypatch, detach, batch_shape):
    """SACLoss's twin critics: stacked parameters under vmap, values and their gradients."""
    calls = _count_fused_calls(monkeypatch)
    encs = [_random_encoder(mt10_embeddings, s, **DETACH_OPTIONS[detach]) for s in (6, 7)]
    params, buffers = stack_module_state(encs)
    obs = torch.randn(*batch_shape, OBS, dtype=torch.float64)  # (T, P): a 2-D batch shape
    task_id = grouped_task_ids(obs[..., 0].numel(), T).view(batch_shape)

    def call(p, b):
        return functional_call(encs[0], (p, b), (obs, task_id))

    results = {}
    for fused in (True, False):
        encs[0].fused = fused
        with task_grouped():
            out = torch.vmap(call)(params, buffers)
        if out.requires_grad:
            leaves = list(params.values())
            grads = torch.autograd.grad(out.pow(2).sum(), leaves, allow_unused=True)
        else:  # fully detached: nothing reaches the parameters, on either path
            grads = (None,) * len(params)
        results[fused] = out, grads
    assert len(calls) == 1  # one batched call for both members
    torch.testing.assert_close(results[True][0], results[False][0])
    assert results[True][0].requires_grad == results[False][0].requires_grad
    for name, got, want in zip(params, results[True][1], results[False][1], strict=True):
        if got is None or want is None:  # cut off by the detach: none, or zeros
            assert all(g is None or not g.any() for g in (got, want)), name
        else:
            torch.testing.assert_close(got, want, msg=name)


def test_fused_under_torch_func_grad(mt10_embeddings):
    enc = _random_encoder(mt10_embeddings, 8)
    obs = torch.randn(2 * T, OBS, dtype=torch.float64)
    task_id = grouped_task_ids(2 * T, T)
    params = {name: p.detach() for name, p in enc.named_parameters()}

    def loss(p):
        with task_grouped():
            return functional_call(enc, p, (obs, task_id)).square().sum()

    grads = {}
    for fused in (True, False):
        enc.fused = fused
        grads[fused] = torch.func.grad(loss)(params)
    for name in params:
        torch.testing.assert_close(grads[True][name], grads[False][name], msg=name)


@pytest.mark.parametrize("transforms", ["grad_of_vmap", "vmap_of_grad"])
def test_fused_under_vmap_and_torch_func_grad(mt10_embeddings, transforms):
    # Per-member gradients of an ensemble, with the gradient transform outside or inside the
    # vmap; inside, the encoder takes its autograd ops (see fused_applies).
    encs = [_random_encoder(mt10_embeddings, s) for s in (10, 11)]
    params, buffers = stack_module_state(encs)
    obs = torch.randn(2 * T, OBS, dtype=torch.float64)
    task_id = grouped_task_ids(2 * T, T)

    def loss(p, b):
        with task_grouped():
            return functional_call(encs[0], (p, b), (obs, task_id)).square().sum()

    def run():
        if transforms == "grad_of_vmap":
            return torch.func.grad(lambda p: torch.vmap(loss)(p, buffers).sum())(params)
        return torch.vmap(torch.func.grad(loss))(params, buffers)

    got, want = fused_and_autograd(encs[0], run)
    for name in params:
        torch.testing.assert_close(got[name], want[name], msg=name)


@FORWARD_AD_WARNING
def test_forward_mode_ad_takes_the_autograd_ops(mt10_embeddings):
    # The fused function has no jvp: torch.func.jvp goes through the autograd path.
    enc = _random_encoder(mt10_embeddings, 12)
    obs = torch.randn(2 * T, OBS, dtype=torch.float64)
    tangent = torch.randn_like(obs)
    task_id = grouped_task_ids(2 * T, T)

    def f(obs):
        with task_grouped():
            return enc(obs, task_id)

    got, want = fused_and_autograd(enc, lambda: torch.func.jvp(f, (obs,), (tangent,)))
    torch.testing.assert_close(got, want)


def test_fused_without_grad_runs_directly(mt10_embeddings, monkeypatch):
    from ptsl_torchrl.modules import care_fused

    applied = record_applications(monkeypatch, care_fused._FusedGroupedCARE)
    enc = _random_encoder(mt10_embeddings, 9)
    obs, task_id = torch.randn(2 * T, OBS, dtype=torch.float64), grouped_task_ids(2 * T, T)
    outputs = {}
    for fused in (True, False):
        enc.fused = fused
        with torch.no_grad(), task_grouped():
            outputs[fused] = enc(obs, task_id)
    torch.testing.assert_close(outputs[True], outputs[False])
    assert not outputs[True].requires_grad and applied == []


def test_fused_leaves_other_attention_networks_to_autograd(mt10_embeddings, monkeypatch):
    # The function knows Linear/ReLU stacks only: anything else keeps the autograd path.
    calls = _count_fused_calls(monkeypatch)
    enc = _encoder(mt10_embeddings)
    enc.attention = torch.nn.Sequential(torch.nn.Linear(50, 4), torch.nn.Tanh())
    obs, task_id = torch.randn(2 * T, OBS), grouped_task_ids(2 * T, T)
    with task_grouped():
        out = enc(obs, task_id)
    enc.task_dispatch = "gather"
    torch.testing.assert_close(out, enc(obs, task_id))
    assert calls == []


# ----------------------------------------------------------------------------- forward_split
class _Split(torch.nn.Module):
    """``[e ; z[task_id]]`` through ``forward_split`` (for functional_call)."""

    def __init__(self, enc):
        super().__init__()
        self.enc = enc

    def forward(self, obs, task_id):
        e, z = self.enc.forward_split(obs, task_id)
        return torch.cat([e, z[task_id]], dim=-1)


@pytest.mark.parametrize("batch", [3 * T, 3 * T + 7])
@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("detach", list(DETACH_OPTIONS))
def test_forward_split_matches_forward(mt10_embeddings, monkeypatch, detach, fused, batch):
    """``e`` and the T task encodings apart: ``forward`` is their row-wise concatenation, and
    a loss through them gives the gradients of the same loss through ``forward``."""
    calls = _count_fused_calls(monkeypatch)
    enc = _random_encoder(mt10_embeddings, 10, **DETACH_OPTIONS[detach])
    enc.fused = fused
    obs = torch.randn(batch, OBS, dtype=torch.float64, requires_grad=True)
    task_id = grouped_task_ids(batch, T)
    inputs = [obs, *enc.parameters()]
    weights = torch.linspace(0.5, 1.5, enc.out_features, dtype=torch.float64)
    with task_grouped():
        e, z = enc.forward_split(obs, task_id)
        out = enc(obs, task_id)
    assert e.shape == (batch, enc.feature_dim) and z.shape == (T, enc.task_encoding_dim)
    assert len(calls) == (2 if fused else 0)
    split_out = torch.cat([e, z[task_id]], dim=-1)
    torch.testing.assert_close(split_out, out)
    assert e.requires_grad == (not enc.detach_state_encoding)
    assert z.requires_grad == (not enc.detach_task_encoding)
    if not out.requires_grad:
        return
    got = torch.autograd.grad((split_out.pow(2) * weights).sum(), inputs, allow_unused=True)
    want = torch.autograd.grad((out.pow(2) * weights).sum(), inputs, allow_unused=True)
    names = ["observation"] + [n for n, _ in enc.named_parameters()]
    for name, g, w in zip(names, got, want, strict=True):
        if w is None or g is None:  # cut off by a detach: none, or zeros
            assert (g is None or not g.any()) and (w is None or not w.any()), name
        else:
            torch.testing.assert_close(g, w, msg=name)


@pytest.mark.parametrize("batch", [2 * T, 2 * T + 3])
def test_forward_split_under_vmap(mt10_embeddings, monkeypatch, batch):
    """SACLoss's twin critics: both outputs batched over the stacked parameters, one call."""
    calls = _count_fused_calls(monkeypatch)
    encs = [_random_encoder(mt10_embeddings, s) for s in (11, 12)]
    params, buffers = stack_module_state(encs)
    obs = torch.randn(batch, OBS, dtype=torch.float64)
    task_id = grouped_task_ids(batch, T)
    split = _Split(encs[0])
    leaves = list(params.values())
    results = {}
    for module, prefix in ((split, "enc."), (encs[0], "")):

        def call(p, b, module=module, prefix=prefix):
            state = {prefix + k: v for k, v in {**p, **b}.items()}
            return functional_call(module, state, (obs, task_id))

        with task_grouped():
            out = torch.vmap(call)(params, buffers)
        results[prefix] = out, torch.autograd.grad(out.pow(2).sum(), leaves)
    assert len(calls) == 2  # one batched call each
    torch.testing.assert_close(results["enc."][0], results[""][0])
    for name, got, want in zip(params, results["enc."][1], results[""][1], strict=True):
        torch.testing.assert_close(got, want, msg=name)


def test_forward_split_is_none_off_the_grouped_path(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    obs, task_id = torch.randn(2 * T, OBS), grouped_task_ids(2 * T, T)
    assert enc.forward_split(obs, task_id) is None  # outside a task_grouped block
    with task_grouped():
        few = T - 1  # a task without a row
        assert enc.forward_split(obs[:few], grouped_task_ids(few, T)) is None
        e, z = enc.forward_split(obs[:-1], task_id[:-1])  # T does not divide B: still apart
        assert e.shape == (2 * T - 1, enc.feature_dim) and z.shape == (T, enc.task_encoding_dim)


# ----------------------------------------------------------------------------- compiled bodies
def _outputs_and_grads(call, leaves):
    """``call()`` and the gradients of a weighted square sum w.r.t. ``leaves`` (None: cut off)."""
    with task_grouped():
        out = call()
    if not out.requires_grad:  # fully detached
        return (out, *(None for _ in leaves))
    weights = torch.linspace(0.5, 1.5, out.shape[-1], dtype=out.dtype)
    return (
        out.detach(),
        *torch.autograd.grad((out.pow(2) * weights).sum(), leaves, allow_unused=True),
    )


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("detach", list(DETACH_OPTIONS))
def test_compiled_bodies_match_python(
    mt10_embeddings, monkeypatch, detach, batch, split, compiled_bodies
):
    enc = _random_encoder(mt10_embeddings, 5, **DETACH_OPTIONS[detach])
    module = _Split(enc) if split else enc
    obs = torch.randn(batch, OBS, dtype=torch.float64, requires_grad=True)
    task_id = grouped_task_ids(batch, T)
    leaves = [obs, *enc.parameters()]
    got, want = python_and_compiled(
        monkeypatch,
        care_fused,
        lambda: _outputs_and_grads(lambda: module(obs, task_id), leaves),
    )
    assert_identical(got, want)


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("batch_shape", [(T, 3), (3 * T + 4,)], ids=["equal", "unequal"])
@pytest.mark.parametrize("detach", ["none", "state", "both"])
def test_compiled_bodies_match_python_under_vmap(
    mt10_embeddings, monkeypatch, detach, batch_shape, split, compiled_bodies
):
    encs = [_random_encoder(mt10_embeddings, s, **DETACH_OPTIONS[detach]) for s in (6, 7)]
    params, buffers = stack_module_state(encs)
    obs = torch.randn(*batch_shape, OBS, dtype=torch.float64)
    task_id = grouped_task_ids(obs[..., 0].numel(), T).view(batch_shape)
    module, prefix = (_Split(encs[0]), "enc.") if split else (encs[0], "")

    def call(p, b):
        state = {prefix + k: v for k, v in {**p, **b}.items()}
        return functional_call(module, state, (obs, task_id))

    def run():
        return _outputs_and_grads(lambda: torch.vmap(call)(params, buffers), list(params.values()))

    got, want = python_and_compiled(monkeypatch, care_fused, run)
    assert_identical(got, want)


@pytest.mark.parametrize("forward_compiled", [True, False])
def test_a_backward_runs_the_bodies_of_its_forward(
    mt10_embeddings, forward_compiled, compiled_bodies
):
    """Switched between forward and backward: the backward reads its own forward's tensors."""
    enc = _random_encoder(mt10_embeddings, 8)
    obs = torch.randn(2 * T, OBS, dtype=torch.float64, requires_grad=True)
    task_id = grouped_task_ids(2 * T, T)
    grads = {}
    for switch in (False, True):
        with native.use_native(forward_compiled), task_grouped():
            out = enc(obs, task_id)
        with native.use_native(forward_compiled != switch):
            grads[switch] = torch.autograd.grad(out.pow(2).sum(), [obs, *enc.parameters()])
    assert_identical(grads[True], grads[False])
