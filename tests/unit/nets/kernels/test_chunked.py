"""nets.kernels.chunked: the chunked pass gives VectorizedMLP's outputs and gradients, and CQL-SAC's
chunked and autograd paths agree step for step."""

import pytest
import torch

import uges_cli.nets.kernels.chunked as chunked
from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.nets.ensemble import VectorizedMLP
from uges_cli.nets.kernels.chunked import chunked_ensemble_mlp, default_chunk_rows

pytestmark = pytest.mark.usefixtures("one_thread")


def _grads(mlp, out, weight):
    mlp.zero_grad(set_to_none=True)
    (out * weight).sum().backward()
    return [p.grad.clone() for p in mlp.parameters()]


@pytest.mark.parametrize("hidden", [(32, 32), (16,), (8, 24, 12)])
@pytest.mark.parametrize("out_dim", [1, 3])
@pytest.mark.parametrize("chunk_rows", [7, 64, 1000])  # uneven last chunk, several chunks, one chunk
def test_float32_matches_autograd_outputs_and_gradients(hidden, out_dim, chunk_rows):
    g = torch.Generator().manual_seed(0)
    mlp = VectorizedMLP(3, 5, hidden, out_dim, impl="loop", generator=g)
    x = torch.randn(150, 5, generator=g)
    weight = torch.randn(3, 150, out_dim, generator=g)  # a loss whose gradient differs per row
    want = mlp(x)
    want_grads = _grads(mlp, want, weight)
    got = chunked_ensemble_mlp(mlp, x, chunk_rows=chunk_rows)
    got_grads = _grads(mlp, got, weight)
    assert got.shape == (3, 150, out_dim) and got.dtype == torch.float32
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    for a, b in zip(got_grads, want_grads):
        assert a.shape == b.shape and a.dtype == torch.float32
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)


def test_bf16_matches_autograd_bf16_and_keeps_float32_grads():
    g = torch.Generator().manual_seed(1)
    mlp = VectorizedMLP(2, 7, (64, 64), 1, impl="loop", generator=g)
    x = torch.randn(300, 7, generator=g)
    weight = torch.randn(2, 300, 1, generator=g)
    want = mlp(x, torch.bfloat16)
    want_grads = _grads(mlp, want, weight)
    got = chunked_ensemble_mlp(mlp, x, torch.bfloat16, chunk_rows=128)
    got_grads = _grads(mlp, got, weight)
    assert got.dtype == torch.float32
    assert torch.allclose(got, want, rtol=1e-2, atol=1e-2)
    for a, b in zip(got_grads, want_grads):
        assert a.dtype == torch.float32
        # the reference rounds its gradients to bf16; the chunked pass sums them in float32
        assert (a - b).abs().max() <= 2e-2 * b.abs().max() + 1e-4


def test_without_onednn_fusion_gives_the_same_result(monkeypatch):
    # a torch build without oneDNN's fused linear+ReLU falls back to addmm + relu_
    g = torch.Generator().manual_seed(2)
    mlp = VectorizedMLP(2, 4, (16, 16), 1, impl="loop", generator=g)
    x = torch.randn(40, 4, generator=g)
    fused = chunked_ensemble_mlp(mlp, x, chunk_rows=16)
    monkeypatch.setattr(chunked, "_linear_relu_for", lambda x: chunked._addmm_relu)
    plain = chunked_ensemble_mlp(mlp, x, chunk_rows=16)
    assert torch.allclose(fused, plain, rtol=1e-6, atol=1e-6)


def test_broken_onednn_op_is_detected_as_missing(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no oneDNN here")

    monkeypatch.setattr(chunked, "_onednn_linear_relu", broken)
    chunked._onednn_linear_relu_works.cache_clear()
    try:
        assert chunked._onednn_linear_relu_works(torch.float32) is False
        assert chunked._linear_relu_for(torch.zeros(2, 2)) is chunked._addmm_relu
    finally:
        chunked._onednn_linear_relu_works.cache_clear()


def test_rejects_per_member_inputs_and_bad_chunks():
    mlp = VectorizedMLP(2, 4, (8,), 1)
    with pytest.raises(ValueError):
        chunked_ensemble_mlp(mlp, torch.randn(2, 5, 4))
    with pytest.raises(ValueError):
        chunked_ensemble_mlp(mlp, torch.randn(5, 4), chunk_rows=0)


def test_default_chunk_is_a_fixed_number_of_bytes():
    assert default_chunk_rows(256, torch.float32) * 256 * 4 == chunked.CHUNK_BYTES
    assert default_chunk_rows(256, torch.bfloat16) == 2 * default_chunk_rows(256, torch.float32)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cql_sac_chunked_and_autograd_paths_train_alike(precision):
    # Same seed, same batches: the two implementations of the critic passes stay within
    # rounding of each other over several full updates (critic, actor, temperature, alpha).
    def learner(sampled_pass):
        cfg = CQLSACConfig(n_critics=3, hidden_sizes=(32, 32), n_action_samples=4, precision=precision,
                           sampled_pass=sampled_pass, seed=0)
        return CQLSACLearner(3, [-2.0, -2.0], [2.0, 2.0], cfg)

    g = torch.Generator().manual_seed(0)
    batches = [{"obs": torch.randn(32, 3, generator=g), "actions": torch.rand(32, 2, generator=g) * 4 - 2,
                "rewards": torch.randn(32, generator=g), "next_obs": torch.randn(32, 3, generator=g),
                "terminated": (torch.rand(32, generator=g) < 0.1).float()} for _ in range(5)]
    runs = {}
    for sampled_pass in ("chunked", "autograd"):
        torch.manual_seed(7)
        L = learner(sampled_pass)
        metrics = [L.update(b) for b in batches]
        runs[sampled_pass] = (L, metrics)
    (a, ma), (b, mb) = runs["chunked"], runs["autograd"]
    tol = 1e-4 if precision == "fp32" else 2e-2
    for x, y in zip(ma, mb):
        for k in x:
            assert x[k] == pytest.approx(y[k], rel=tol, abs=tol), k
    for p, q in zip(a.critic.parameters(), b.critic.parameters()):
        assert torch.allclose(p, q, rtol=tol, atol=tol)


def test_auto_chunks_only_activations_larger_than_one_chunk():
    def learner(**kw):
        return CQLSACLearner(3, [-1.0], [1.0], CQLSACConfig(n_critics=2, hidden_sizes=(256, 256), **kw))

    fp32 = learner(precision="fp32")
    rows = default_chunk_rows(256, torch.float32)
    assert not fp32.uses_chunked_pass(rows) and fp32.uses_chunked_pass(rows + 1)
    bf16 = learner(precision="bf16")
    assert not bf16.uses_chunked_pass(2 * rows) and bf16.uses_chunked_pass(2 * rows + 1)
    assert learner(sampled_pass="chunked").uses_chunked_pass(1)
    assert not learner(sampled_pass="autograd").uses_chunked_pass(10 ** 6)
    with pytest.raises(ValueError):
        CQLSACConfig(sampled_pass="fused")
