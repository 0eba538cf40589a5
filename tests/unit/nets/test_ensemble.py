"""Encoders and the Q-ensemble: shapes, independence of members, the two compute paths."""

import pytest
import torch

from uges_cli.nets import (
    CPU_LOOP_MIN_ROWS,
    EnsembleQuantileCritic,
    VectorizedMLP,
    conv_output_shape,
    make_encoder,
)

STATE = (7,)
IMAGE = (2, 48, 48)


pytestmark = pytest.mark.usefixtures("one_thread")


def make_obs(shape, b=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    if len(shape) == 3:
        return torch.randint(0, 256, (b, *shape), dtype=torch.uint8, generator=g)
    return torch.randn(b, *shape, generator=g)


def member_slice(critic, name, tensor, m):
    """The part of a parameter (or its grad) that belongs to member m; None if shared."""
    if name.startswith("mlp."):
        return tensor[m]  # [M, in, out] / [M, 1, out]
    if critic.image_encoder == "per_member":
        c = tensor.shape[0] // critic.n_members  # conv out-channels are member-major
        return tensor[m * c:(m + 1) * c]
    return None


def member_params(critic, m):
    """``(name, slice)`` of every parameter that belongs to member m."""
    out = []
    for name, p in critic.named_parameters():
        part = member_slice(critic, name, p, m)
        if part is not None:
            out.append((name, part))
    return out


@pytest.mark.parametrize("obs_shape", [STATE, IMAGE, (1, 45, 60)])
@pytest.mark.parametrize("m", [1, 10])
def test_shapes(obs_shape, m):
    critic = EnsembleQuantileCritic(obs_shape, n_actions=4, n_quantiles=20, n_members=m)
    z = critic(make_obs(obs_shape, b=3))
    assert z.shape == (m, 3, 4, 20)
    assert critic.q_values(make_obs(obs_shape, b=3)).shape == (m, 3, 4)


def test_single_quantile_is_mean_q():
    critic = EnsembleQuantileCritic(STATE, n_actions=3, n_quantiles=1, n_members=2)
    z = critic(make_obs(STATE))
    assert z.shape == (2, 5, 3, 1)
    assert torch.equal(critic.q_values(make_obs(STATE)), z.squeeze(-1))


def test_encoders():
    mlp = make_encoder(STATE, hidden_sizes=(32, 16))
    assert mlp.out_dim == 16 and mlp(make_obs(STATE)).shape == (5, 16)
    cnn = make_encoder(IMAGE)
    assert cnn.out_dim == 16  # 48 -> 22 -> 9 -> 5 -> 1, 16 channels
    assert conv_output_shape((2, 100, 100)) == (16, 14, 14)
    assert make_encoder((2, 100, 100)).out_dim == 16 * 14 * 14
    x = make_obs(IMAGE)
    assert cnn(x).shape == (5, 16)
    # scaled by 1/255 inside: uint8 and the same values as float agree
    torch.testing.assert_close(cnn(x), cnn(x.float()))
    per_member = make_encoder(IMAGE, n_members=3)
    assert per_member(x).shape == (3, 5, 16)
    with pytest.raises(ValueError):
        make_encoder((1, 20, 20))  # too small for four 5x5 convs
    with pytest.raises(ValueError):
        make_encoder((4, 4))


@pytest.mark.parametrize("obs_shape,enc", [(STATE, "per_member"), (IMAGE, "per_member"),
                                           (IMAGE, "shared")])
def test_members_differ_at_init(obs_shape, enc):
    critic = EnsembleQuantileCritic(obs_shape, 4, 8, n_members=4, image_encoder=enc)
    z = critic(make_obs(obs_shape))
    for i in range(4):
        for j in range(i + 1, 4):
            assert not torch.allclose(z[i], z[j])
    pi, pj = dict(member_params(critic, 0)), dict(member_params(critic, 1))
    for name in pi:
        assert not torch.equal(pi[name], pj[name]), name


@pytest.mark.parametrize("impl", ["batched", "loop"])
@pytest.mark.parametrize("obs_shape,enc", [(STATE, "per_member"), (IMAGE, "per_member"),
                                           (IMAGE, "shared")])
def test_members_are_gradient_independent(obs_shape, enc, impl):
    m = 3
    critic = EnsembleQuantileCritic(obs_shape, 4, 8, n_members=m, impl=impl, image_encoder=enc)
    z = critic(make_obs(obs_shape))
    (z[1] ** 2).sum().backward()  # a loss of member 1 only
    for name, p in critic.named_parameters():
        g = p.grad
        assert g is not None, name
        if member_slice(critic, name, g, 1) is None:
            continue
        assert torch.count_nonzero(member_slice(critic, name, g, 1)) > 0, name
        for other in (0, 2):
            assert torch.count_nonzero(member_slice(critic, name, g, other)) == 0, (name, other)
    if enc == "shared":  # the shared CNN is trained by every member: documented trade-off
        assert all(torch.count_nonzero(p.grad) > 0 for p in critic.encoder.parameters())


@pytest.mark.parametrize("obs_shape,enc", [(STATE, "per_member"), (IMAGE, "per_member"),
                                           (IMAGE, "shared")])
def test_batched_and_loop_agree(obs_shape, enc):
    torch.manual_seed(0)
    a = EnsembleQuantileCritic(obs_shape, 4, 16, n_members=5, impl="batched", image_encoder=enc)
    b = EnsembleQuantileCritic(obs_shape, 4, 16, n_members=5, impl="loop", image_encoder=enc)
    b.load_state_dict(a.state_dict())  # same layout either way
    x = make_obs(obs_shape, b=6)
    za, zb = a(x), b(x)
    torch.testing.assert_close(za, zb, rtol=1e-5, atol=1e-6)
    (za ** 2).mean().backward()
    (zb ** 2).mean().backward()
    for (name, pa), pb in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-4, atol=1e-6, msg=name)
    # switching the path on one module gives the same numbers too
    a.impl = "loop"
    torch.testing.assert_close(a(x), za, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError):
        a.impl = "fast"


def test_auto_impl_rule():
    mlp = VectorizedMLP(10, 7, (16,), 4, impl="auto")
    cpu = torch.device("cpu")
    assert mlp.resolve_impl(32, cpu) == "batched"
    assert mlp.resolve_impl(CPU_LOOP_MIN_ROWS, cpu) == "loop"
    assert mlp.resolve_impl(CPU_LOOP_MIN_ROWS, torch.device("cuda")) == "batched"
    assert VectorizedMLP(1, 7, (16,), 4).resolve_impl(10**5, cpu) == "batched"
    assert VectorizedMLP(10, 7, (16,), 4, impl="loop").resolve_impl(1, cpu) == "loop"
    # a batch big enough to take the loop path still matches the batched result
    x = torch.randn(CPU_LOOP_MIN_ROWS, 7)
    auto = mlp(x)
    mlp.impl = "batched"
    torch.testing.assert_close(auto, mlp(x), rtol=1e-5, atol=1e-6)


def test_init_is_seeded_by_generator():
    a = EnsembleQuantileCritic(IMAGE, 4, 8, 3, generator=torch.Generator().manual_seed(5))
    b = EnsembleQuantileCritic(IMAGE, 4, 8, 3, generator=torch.Generator().manual_seed(5))
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)


def test_parameters_are_few_batched_tensors():
    critic = EnsembleQuantileCritic(STATE, 4, 200, n_members=10)
    shapes = [tuple(p.shape) for p in critic.parameters()]
    assert shapes == [(10, 7, 256), (10, 1, 256), (10, 256, 256), (10, 1, 256),
                      (10, 256, 800), (10, 1, 800)]


@pytest.mark.parametrize("impl", ["batched", "loop"])
def test_bf16_cnn_agrees_with_float32_to_bf16_rounding(impl):
    gen = torch.Generator().manual_seed(3)
    enc = make_encoder((2, 48, 48), n_members=3, generator=gen, impl=impl)
    obs = torch.randint(0, 256, (5, 2, 48, 48), dtype=torch.uint8, generator=gen)
    ref = enc(obs)
    enc.compute_dtype = torch.bfloat16
    low = enc(obs)
    assert low.dtype == torch.float32 and low.shape == ref.shape
    err = (low - ref).abs().max() / ref.abs().max()
    assert 0 < err < 0.05, err  # bf16 has 8 significant bits: close, but not the same numbers
    low.sum().backward()  # gradients reach the float32 parameters
    assert all(c.weight.grad is not None and c.weight.grad.dtype == torch.float32 for c in enc.convs)


def test_cnn_reads_channels_last_and_contiguous_images_alike():
    enc = make_encoder((2, 48, 48), n_members=2, generator=torch.Generator().manual_seed(0))
    obs = torch.randint(0, 256, (3, 2, 48, 48), dtype=torch.uint8)
    torch.testing.assert_close(enc(obs), enc(obs.contiguous(memory_format=torch.channels_last)))


def test_auto_cnn_path_depends_on_device_and_dtype():
    enc = make_encoder(IMAGE, n_members=3)
    cpu = torch.device("cpu")
    assert enc.resolve_impl(cpu) == "loop"
    enc.compute_dtype = torch.bfloat16
    assert enc.resolve_impl(cpu) == "batched"
    assert make_encoder(IMAGE, n_members=3).resolve_impl(torch.device("cuda")) == "batched"
