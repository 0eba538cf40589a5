"""The per-member CNN on CPU: one autograd node with a hand-written backward.

``ConvEncoder(n_members=M)`` holds M CNNs as one grouped CNN (``nets.encoders``).
Run through autograd on CPU, most of a step's time goes to work around the
convolutions rather than into them (``torch.profiler``): the first layer's output
is the largest tensor of the step (``[B, M*16, h, w]``); it is copied between
memory layouts (with one input channel, channels-last and contiguous strides are
the same, so oneDNN writes it channels-first and the next layer copies it back),
passed over by ReLU, by ReLU's backward and by the bias gradient; the first
convolution (1 input channel) runs far below the matmul rate, and the stride-2
grouped convolution's backward is the slowest call of the step.
:func:`member_cnn` computes the same network with:

- **The first layer as one matmul.** Every member reads the same image, so the
  first convolution of all M members is ``patches @ W^T``, ReLU inside oneDNN's
  matmul and the bias as the weight of a column of ones. Its output rows are
  already the channels-last layout the grouped convolutions read. The patches are
  cut from the uint8 image and the 1/255 pixel scale is folded into the weights.
- **Space-to-depth for the stride-2 second layer**, where the first layer's output
  has even height and width: each patch row computes a 2x2 block of first-layer
  outputs (the kernel placed at the four offsets of a 7x7 window), so the output
  comes out folded 2x2 into channels, and the second layer is the same function
  as a stride-1 3x3 convolution on 4x the channels (its 5x5 kernel zero-padded to
  6x6 and folded alike). oneDNN's stride-1 kernels, with 64 instead of 16 input
  channels per group, are faster than its stride-2 ones, forward and backward.
- **Grouped convolutions** (``groups=M``) for the other layers, channels-last,
  bias and ReLU fused into oneDNN's convolution; a last layer whose kernel covers
  its whole input (1x1 output, as on 48x48 images) as one batched matmul.
- **One backward for the stack**: ReLU masks applied in place from the saved
  outputs, oneDNN's convolution backward for data and weights, bias gradients as
  row sums, the first layer's weight and bias gradients as one matmul with the
  patches.

The arithmetic is ``dtype`` (bfloat16 on CPUs with AVX512-BF16/AMX, where the
speed comes from; float32 gives the autograd form's numbers to float32 rounding);
parameters, their gradients and the output are float32. The output is
``[M, B, F]`` with ``F`` in ``ConvEncoder``'s ``(c, h, w)`` order.
"""

from __future__ import annotations

import functools
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["member_cnn", "member_cnn_available"]

_CL = torch.channels_last


@functools.lru_cache(maxsize=None)
def member_cnn_available(dtype: torch.dtype) -> bool:
    """Whether this torch build has the oneDNN fused ops :func:`member_cnn` uses, in ``dtype``,
    and they agree with the plain ops (checked once on a tiny input)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        g = torch.Generator().manual_seed(0)
        x = torch.randn(2, 4, 7, 7, generator=g).to(dtype).contiguous(memory_format=_CL)
        w = torch.randn(4, 2, 3, 3, generator=g).to(dtype).contiguous(memory_format=_CL)
        b = torch.randn(4, generator=g).to(dtype)
        got = _conv_relu(x, w, b, 1, 2)
        want = torch.relu(F.conv2d(x, w, b, groups=2))
        p, wl = (torch.randn(*s, generator=g).to(dtype) for s in ((5, 3), (4, 3)))
        got_l = _linear_relu(p, wl, None)
        want_l = torch.relu(F.linear(p, wl))
        return (torch.allclose(got.float(), want.float(), rtol=2e-2, atol=2e-2)
                and torch.allclose(got_l.float(), want_l.float(), rtol=2e-2, atol=2e-2))
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


def _linear_relu(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``relu(x @ weight^T + bias)``, ReLU inside oneDNN's matmul."""
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")


def _conv_relu(x: Tensor, weight: Tensor, bias: Tensor, stride: int, groups: int) -> Tensor:
    """``relu(conv2d(x, weight, bias))``, bias and ReLU inside oneDNN's convolution."""
    return torch.ops.mkldnn._convolution_pointwise(
        x, weight, bias, [0, 0], [stride, stride], [1, 1], groups, "relu", [], "")


_SAME_SIZE_INT = {torch.bfloat16: torch.int16, torch.float16: torch.int16, torch.float32: torch.int32,
                  torch.float64: torch.int64}


def _relu_mask_(grad: Tensor, out: Tensor) -> Tensor:
    """ReLU's backward in place: ``grad`` where ``out > 0``, else 0 (``out`` a ReLU output).

    Done on the integer views of the two tensors: a float is > 0 exactly when its bit
    pattern, read as a signed integer, is (+0.0 is 0, negatives and -0.0 have the sign
    bit set), and the integer kernel is several times faster than the bfloat16 one,
    which converts every element to float32 and back.
    """
    int_dtype = _SAME_SIZE_INT[grad.dtype]
    g = grad.view(int_dtype)
    torch.ops.aten.threshold_backward.grad_input(g, out.view(int_dtype), 0, grad_input=g)
    return grad


def _patches(obs: Tensor, window: int, stride: int) -> Tensor:
    """``[B, C, H, W]`` -> ``[B*h*w, C*window*window + 1]`` in ``obs``'s dtype (the last column
    all ones), rows ``(b, y, x)``, columns ``(c, wy, wx)``."""
    b, c, h, w = obs.shape
    oh, ow = (h - window) // stride + 1, (w - window) // stride + 1
    obs = obs.contiguous()
    view = obs.as_strided((b, oh, ow, c, window, window),
                          (c * h * w, stride * w, stride, h * w, w, 1))
    out = obs.new_empty(b * oh * ow, c * window * window + 1)
    out[:, :-1].view(b, oh, ow, c, window, window).copy_(view)
    out[:, -1] = 1
    return out


class _MemberCNN(torch.autograd.Function):
    """Forward and backward of :func:`member_cnn`'s network in its computed form: the first
    layer a matmul of image patches with ``w_first`` (bias as the last column), then grouped
    convolutions (params: w, b per layer)."""

    @staticmethod
    def forward(ctx, obs: Tensor, n_members: int, window: int, stride: int,
                strides: tuple[int, ...], dtype: torch.dtype, w_first: Tensor, *params: Tensor) -> Tensor:
        m, b, _, height, width = n_members, *obs.shape
        oh, ow = (height - window) // stride + 1, (width - window) // stride + 1
        patches = _patches(obs, window, stride).to(dtype)
        h = _linear_relu(patches, w_first.to(dtype), None)  # [B*h*w, channels]
        h = h.view(b, oh, ow, -1).permute(0, 3, 1, 2)  # channels-last [B, channels, h, w]
        acts = [h]
        conv_w = [w.to(dtype).contiguous(memory_format=_CL) for w in params[0::2]]
        biases = [bias.to(dtype) for bias in params[1::2]]
        # a last layer whose kernel covers its whole input (1x1 output; 48x48 images) is a
        # per-member matmul, far cheaper than a convolution call of that size
        dense_top = _covers_input(obs.shape[2:], window, stride, conv_w, strides)
        for w, bias, s in zip(conv_w[:-1] if dense_top else conv_w, biases, strides):
            h = _conv_relu(h, w, bias, s, m)
            acts.append(h)
        ctx.n_members, ctx.strides, ctx.dense_top = m, strides, dense_top
        if dense_top:
            x, w_top = _top_as_matmul(h, conv_w[-1], m)
            top = torch.baddbmm(biases[-1].view(m, 1, -1), x, w_top).relu_()  # [M, B, c]
            ctx.save_for_backward(patches, *acts, *conv_w[:-1], x, w_top, top)
            return top.float()
        ctx.save_for_backward(patches, *acts, *conv_w)
        c, fh, fw = h.shape[1] // m, h.shape[2], h.shape[3]
        # [B, h, w, M, c] in memory -> [M, B, c, h, w] float32: ConvEncoder's feature order
        out = torch.empty(m, b, c, fh, fw, device=h.device)
        out.copy_(h.permute(0, 2, 3, 1).unflatten(3, (m, c)).permute(3, 0, 4, 1, 2))
        return out.view(m, b, c * fh * fw)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        m, strides, dense_top = ctx.n_members, ctx.strides, ctx.dense_top
        saved = list(ctx.saved_tensors)
        n_convs = len(strides) - int(dense_top)
        patches, acts, conv_w = saved[0], saved[1:2 + n_convs], saved[2 + n_convs:2 + 2 * n_convs]
        top_grads: list[Tensor] = []
        if dense_top:
            x, w_top, top = saved[2 + 2 * n_convs:]
            g = _relu_mask_(grad_out.to(top.dtype, copy=True), top)  # [M, B, c]
            gx = torch.bmm(g, w_top.transpose(1, 2))  # [M, B, k*k*c_in]
            gw = torch.bmm(x.transpose(1, 2), g).float()  # [M, k*k*c_in, c]
            top_grads = [_top_weight_grad(gw, acts[-1].shape[1] // m),
                         g.sum(1, dtype=torch.float32).flatten()]
            g = _top_input_grad(gx, acts[-1].shape, m)
        else:
            b, mc, fh, fw = acts[-1].shape
            c = mc // m
            # [M, B, c, h, w] float32 -> channels-last [B, M*c, h, w] in the compute dtype
            g = torch.empty(b, fh, fw, m, c, dtype=acts[-1].dtype, device=grad_out.device)
            g.copy_(grad_out.view(m, b, c, fh, fw).permute(1, 3, 4, 0, 2))
            g = g.view(b, fh, fw, mc).permute(0, 3, 1, 2)
        conv_grads: list[Tensor] = []
        for i in range(n_convs - 1, -1, -1):
            g = _relu_mask_(g, acts[i + 1])  # in place: g is this backward's own buffer
            # the bias gradient as a plain sum over the channels-last rows: oneDNN's is slower
            gb = g.permute(0, 2, 3, 1).reshape(-1, g.shape[1]).sum(0, dtype=torch.float32)
            w = conv_w[i]
            g, gw, _ = torch.ops.aten.convolution_backward(
                g, acts[i], w, None, [strides[i]] * 2, [0, 0], [1, 1], False, [0, 0], m,
                [True, True, False])
            conv_grads[:0] = [gw.float(), gb]
        # the first layer: rows [B*h*w, channels], the mask, then the weight (and, from the
        # patches' column of ones, the bias) gradient in one matmul
        channels = g.shape[1]
        g = g.permute(0, 2, 3, 1).reshape(-1, channels)
        g = _relu_mask_(g, acts[0].permute(0, 2, 3, 1).reshape(-1, channels))
        grad_first = torch.mm(g.t(), patches).float()
        return (None, None, None, None, None, None, grad_first, *conv_grads, *top_grads)


def _covers_input(in_hw, window, stride, conv_w, strides) -> bool:
    """Whether the last layer's kernel is exactly the size of its input (a 1x1 output)."""
    hw = [(n - window) // stride + 1 for n in in_hw]
    for w, s in zip(conv_w[:-1], strides[:-1]):
        hw = [(n - w.shape[-1]) // s + 1 for n in hw]
    return hw == list(conv_w[-1].shape[2:])


def _top_as_matmul(h: Tensor, w: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """Channels-last ``h [B, M*c_in, k, k]`` and grouped ``w [M*c, c_in, k, k]`` ->
    ``x [M, B, k*k*c_in]``, ``w [M, k*k*c_in, c]`` (rows ``(ky, kx, c_in)``)."""
    b, mc_in, kh, kw = h.shape
    c_in = mc_in // m
    x = h.permute(0, 2, 3, 1).reshape(b, kh, kw, m, c_in).permute(3, 0, 1, 2, 4).reshape(m, b, -1)
    w = w.reshape(m, -1, c_in, kh, kw).permute(0, 3, 4, 2, 1).reshape(m, kh * kw * c_in, -1)
    return x, w


def _top_weight_grad(gw: Tensor, c_in: int) -> Tensor:
    """``[M, k*k*c_in, c]`` -> Conv2d's ``[M*c, c_in, k, k]``."""
    m, kkc, c = gw.shape
    k = int(round((kkc // c_in) ** 0.5))
    return gw.view(m, k, k, c_in, c).permute(0, 4, 3, 1, 2).reshape(m * c, c_in, k, k)


def _top_input_grad(gx: Tensor, shape: torch.Size, m: int) -> Tensor:
    """``[M, B, k*k*c_in]`` -> channels-last ``[B, M*c_in, k, k]``."""
    b, mc_in, kh, kw = shape
    out = torch.empty(b, kh, kw, m, mc_in // m, dtype=gx.dtype, device=gx.device)
    out.copy_(gx.view(m, b, kh, kw, -1).permute(1, 2, 3, 0, 4))
    return out.view(b, kh, kw, mc_in).permute(0, 3, 1, 2)


def _space_to_depth_ok(in_hw: Sequence[int], kernel: int, strides: Sequence[int]) -> bool:
    """Whether the second layer (stride 2) can run as a stride-1 convolution on the first
    layer's output folded 2x2 into channels: that output's height and width are even."""
    if len(strides) < 2 or strides[1] != 2:
        return False
    return all(((n - kernel) // strides[0] + 1) % 2 == 0 for n in in_hw)


def member_cnn(obs: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor], n_members: int,
               strides: Sequence[int], dtype: torch.dtype = torch.bfloat16,
               space_to_depth: bool | None = None) -> Tensor:
    """M CNNs on one uint8 image batch: ``[B, C, H, W] -> [M, B, F]`` float32 (module docstring).

    Args:
        obs: uint8 ``[B, C, H, W]`` images (float input is read on the same 0..255 scale).
        weights, biases: ``ConvEncoder``'s float32 parameters, layer by layer: the first
            ``[M*c, C, k, k]`` (ungrouped), the others ``[M*c, c, k, k]`` (grouped by member).
        n_members: M.
        strides: one per layer.
        dtype: arithmetic of the convolutions (bfloat16 or float32).
        space_to_depth: run a stride-2 second layer as a stride-1 convolution with a 3x3
            kernel on the first layer's output folded 2x2 into channels (module docstring);
            ``None``: where the sizes allow it.
    """
    if len(weights) < 2:
        raise ValueError("member_cnn wants at least two layers")
    m, kernel = int(n_members), int(weights[0].shape[-1])
    strides = [int(s) for s in strides]
    w1, b1 = weights[0], biases[0]
    convs = [[w, b] for w, b in zip(weights[1:], biases[1:])]
    conv_strides = strides[1:]
    window, stride = kernel, strides[0]
    if space_to_depth is None:
        space_to_depth = _space_to_depth_ok(obs.shape[2:], kernel, strides)
    if space_to_depth:
        f, s1 = 2, strides[0]
        window, stride = kernel + s1 * (f - 1), s1 * f
        # each patch row computes the f x f first-layer outputs of one folded pixel: the
        # kernel placed at the f*f offsets of a larger window, output columns (m, dy, dx, c)
        shifted = [F.pad(w1, (s1 * dx, window - kernel - s1 * dx, s1 * dy, window - kernel - s1 * dy))
                   for dy in range(f) for dx in range(f)]
        cw = w1.shape[0] // m
        w1 = torch.stack(shifted).view(f * f, m, cw, -1).transpose(0, 1).reshape(m * f * f * cw, -1)
        b1 = b1.view(m, 1, cw).expand(m, f * f, cw).reshape(-1)
        # the stride-2 kernel, zero-padded to a multiple of 2, as a stride-1 kernel over the
        # folded channels (dy, dx, c) of its member
        w2 = convs[0][0]
        k2 = -(-w2.shape[-1] // f)
        pad = k2 * f - w2.shape[-1]
        w2 = F.pad(w2, (0, pad, 0, pad)).unflatten(3, (k2, f)).unflatten(2, (k2, f))  # [o, c, KY, dy, KX, dx]
        convs[0][0] = w2.permute(0, 3, 5, 1, 2, 4).reshape(w2.shape[0], f * f * w2.shape[1], k2, k2)
        conv_strides[0] = 1
    w_first = torch.cat([w1.flatten(1) * (1.0 / 255.0), b1[:, None]], 1)
    params = [p for pair in convs for p in pair]
    return _MemberCNN.apply(obs, m, window, stride, tuple(conv_strides), dtype, w_first, *params)
