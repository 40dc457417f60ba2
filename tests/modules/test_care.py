"""Tests for the CARE mixture-of-encoders and its language task encoder."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, stack_module_state

from ptsl_torchrl.modules import care, grouped_task_ids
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


def general_path(monkeypatch):
    """From now on in the test, encoders take their general (row gather) path whatever the ids."""
    monkeypatch.setattr(care, "by_task_layout", lambda ids, t, grouped, general, ops: general(*ops))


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


@pytest.mark.parametrize("ids", ["random", "grouped", "shuffled"])
def test_matches_explicit_mixture(mt10_embeddings, ids):
    """Compare with a per-sample, per-expert loop written from the CAREEncoder equations."""
    enc = _encoder(mt10_embeddings)
    with torch.no_grad():
        for p in (enc.expert_in.bias, enc.expert_out.bias):
            p.normal_()
    obs, task_id = _inputs((2 * T,))
    if ids != "random":  # task-grouped: the batched path; shuffled: the gather
        task_id = grouped_task_ids(2 * T, T)
        if ids == "shuffled":
            task_id = task_id[torch.randperm(2 * T)]
    te = enc.task_encoder
    rows = []
    for b in range(2 * T):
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
    torch.testing.assert_close(weights.sum(-1), torch.ones(2 * T))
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
def test_grouped_path_matches_the_gather(mt10_embeddings, monkeypatch, detach):
    """The grouped path (task rows broadcast over blocks) against the id gather: values, grads."""
    results = {}
    for path in ("grouped", "gather"):
        if path == "gather":
            general_path(monkeypatch)
        enc = _encoder(mt10_embeddings, **detach)
        obs = torch.randn(4 * T, OBS, generator=torch.Generator().manual_seed(3))
        out = enc(obs, grouped_task_ids(4 * T, T))
        # Weight e and z differently, so that each part's gradient path is checked.
        (out.pow(2) * torch.linspace(0.5, 1.5, out.shape[-1])).sum().backward()
        results[path] = (out, [p.grad for p in enc.parameters()])
    torch.testing.assert_close(results["grouped"][0], results["gather"][0])
    for got, want in zip(results["grouped"][1], results["gather"][1], strict=True):
        # A part cut off by a detach gets no gradient (None) or an exact zero through a
        # shared gather: the same for the optimiser.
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


def test_grouped_path_under_vmap_and_batch_shapes(mt10_embeddings, monkeypatch):
    """Grouped ids with a (T, P) batch shape and under SACLoss's vmap give the gather's values."""
    obs = torch.randn(T, 3, OBS, generator=torch.Generator().manual_seed(4))
    task_id = grouped_task_ids(3 * T, T).view(T, 3)
    encs, vmapped = _twin_encoders(mt10_embeddings, obs, task_id)
    got, got_one = vmapped(), encs[1](obs, task_id)
    general_path(monkeypatch)
    want = torch.stack([e(obs, task_id) for e in encs])
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(got_one, want[1])


def test_random_ids_match_row_by_row(mt10_embeddings):
    enc = _encoder(mt10_embeddings)
    obs, task_id = _inputs((20,))  # random ids: only the gather is right
    expected = torch.stack([enc(obs[i : i + 1], task_id[i : i + 1])[0] for i in range(20)])
    torch.testing.assert_close(enc(obs, task_id), expected)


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
