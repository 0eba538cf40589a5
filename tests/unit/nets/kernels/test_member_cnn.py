"""The per-member CNN's CPU form (nets.kernels.member_cnn) against the autograd form it replaces."""

import pytest
import torch

from uges_cli.nets.encoders import ConvEncoder, make_encoder
from uges_cli.nets.kernels import member_cnn as member_cnn_module
from uges_cli.nets.kernels.member_cnn import member_cnn, member_cnn_available

# 48x48: space-to-depth and a 1x1 last layer; 2x100x100: space-to-depth only;
# 45x60: odd first-layer output, neither
SHAPES = [(1, 48, 48), (2, 100, 100), (2, 45, 60)]


def _params(enc):
    return [c.weight for c in enc.convs], [c.bias for c in enc.convs]


def _grads(enc, out, grad):
    enc.zero_grad(set_to_none=True)
    (out * grad).sum().backward()
    return [p.grad.clone() for p in enc.parameters()]


def _loop_reference(enc, obs, grad):
    """Output and parameter gradients of the float32 autograd loop form."""
    enc.impl, enc.compute_dtype = "loop", None
    out = enc(obs)
    return out.detach(), _grads(enc, out, grad)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("space_to_depth", [False, None])
def test_float32_matches_the_autograd_loop(shape, space_to_depth, one_thread):
    gen = torch.Generator().manual_seed(0)
    enc = ConvEncoder(shape, n_members=3, generator=gen)
    obs = torch.randint(0, 256, (4, *shape), dtype=torch.uint8, generator=gen)
    grad = torch.randn(3, 4, enc.out_dim, generator=gen)
    want, want_grads = _loop_reference(enc, obs, grad)
    weights, biases = _params(enc)
    got = member_cnn(obs, weights, biases, 3, [2, 2, 1, 1], torch.float32, space_to_depth)
    assert got.shape == want.shape == (3, 4, enc.out_dim) and got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    # gradients to 1e-3 of their largest entry, not to float32 rounding: a pre-activation
    # within rounding of 0 can fall on the other side of ReLU in the other form, and then
    # its unit's whole gradient term differs (a wrong backward is off by O(1))
    for g, w in zip(_grads(enc, got, grad), want_grads):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-3 * float(w.abs().max()))


def test_members_are_independent(one_thread):
    """Member m's output and gradients depend on member m's weights only."""
    gen = torch.Generator().manual_seed(1)
    enc = ConvEncoder((1, 48, 48), n_members=3, generator=gen)
    obs = torch.randint(0, 256, (4, 1, 48, 48), dtype=torch.uint8, generator=gen)
    weights, biases = _params(enc)
    out = member_cnn(obs, weights, biases, 3, [2, 2, 1, 1], torch.bfloat16)
    out[1].sum().backward()
    for conv in enc.convs:
        c = conv.weight.shape[0] // 3
        assert conv.weight.grad[c:2 * c].abs().sum() > 0
        assert conv.weight.grad[:c].abs().sum() == 0 and conv.weight.grad[2 * c:].abs().sum() == 0
    with torch.no_grad():
        enc.convs[2].weight[:16] += 1.0  # member 0's third layer
        again = member_cnn(obs, weights, biases, 3, [2, 2, 1, 1], torch.bfloat16)
    assert torch.equal(again[1:], out[1:].detach()) and not torch.equal(again[0], out[0].detach())


@pytest.mark.parametrize("shape", SHAPES[:2])
def test_bfloat16_is_float32_to_bf16_rounding(shape, one_thread):
    gen = torch.Generator().manual_seed(2)
    enc = ConvEncoder(shape, n_members=2, generator=gen)
    obs = torch.randint(0, 256, (16, *shape), dtype=torch.uint8, generator=gen)
    grad = torch.randn(2, 16, enc.out_dim, generator=gen)
    want, want_grads = _loop_reference(enc, obs, grad)
    got = member_cnn(obs, *_params(enc), 2, [2, 2, 1, 1], torch.bfloat16)
    err = (got - want).abs().max() / want.abs().max()
    assert 0 < err < 0.03, err  # 8 significant bits: close, not equal
    for g, w in zip(_grads(enc, got, grad), want_grads):
        cos = torch.nn.functional.cosine_similarity(g.flatten(), w.flatten(), dim=0)
        assert cos > 0.98, cos  # the autograd bf16 form it replaced: 0.984-0.9997 on these inputs


def test_encoder_takes_this_path_for_bf16_on_cpu_and_is_deterministic(one_thread):
    gen = torch.Generator().manual_seed(3)
    enc = make_encoder((2, 48, 48), n_members=3, generator=gen, compute_dtype=torch.bfloat16)
    obs = torch.randint(0, 256, (5, 2, 48, 48), dtype=torch.uint8, generator=gen)
    assert member_cnn_available(torch.bfloat16)
    direct = member_cnn(obs, *_params(enc), 3, [2, 2, 1, 1], torch.bfloat16)
    assert torch.equal(enc(obs), direct) and torch.equal(enc(obs), enc(obs))
    # float input on the 0..255 scale and channels-last uint8 read the same
    assert torch.equal(enc(obs.float()), direct)
    assert torch.equal(enc(obs.contiguous(memory_format=torch.channels_last)), direct)


def test_shared_cnn_returns_batch_by_features(one_thread):
    gen = torch.Generator().manual_seed(4)
    enc = make_encoder((1, 48, 48), generator=gen)  # one CNN for all heads
    obs = torch.randint(0, 256, (3, 1, 48, 48), dtype=torch.uint8, generator=gen)
    want = enc(obs)  # float32: the autograd form
    enc.impl = "batched"
    got = enc(obs)
    assert got.shape == want.shape == (3, enc.out_dim)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_falls_back_to_grouped_convolutions_without_the_onednn_ops(monkeypatch, one_thread):
    gen = torch.Generator().manual_seed(5)
    enc = make_encoder((1, 48, 48), n_members=2, generator=gen, impl="batched")
    obs = torch.randint(0, 256, (3, 1, 48, 48), dtype=torch.uint8, generator=gen)
    fused = enc(obs)
    monkeypatch.setattr("uges_cli.nets.encoders.member_cnn_available", lambda dtype: False)
    monkeypatch.setattr(member_cnn_module, "member_cnn",
                        lambda *a, **k: pytest.fail("member_cnn called without its ops"))
    torch.testing.assert_close(enc(obs), fused, rtol=1e-5, atol=1e-6)


def test_rejects_a_single_layer():
    with pytest.raises(ValueError, match="two layers"):
        member_cnn(torch.zeros(1, 1, 8, 8, dtype=torch.uint8), [torch.zeros(4, 1, 3, 3)], [torch.zeros(4)], 2, [1])
