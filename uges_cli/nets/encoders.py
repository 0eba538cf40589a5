"""Observation encoders: obs -> features.

- 1-D state vectors: an MLP (``MLPEncoder``).
- uint8 channel-first images ``[C, H, W]``: the OffWorld authors' small CNN
  (``ConvEncoder``): four Conv2d with 16 channels, kernel 5, strides 2, 2, 1, 1,
  ReLU after each, then flatten. Pixels are scaled by 1/255 inside the encoder,
  so datasets and samplers keep uint8 images (4x less memory and copying).

``ConvEncoder(n_members=M)`` is M independent CNNs in one module. Its weights
are stored as one grouped CNN: the first convolution is an ordinary Conv2d with
``M * 16`` output channels (all members read the same image), the others are
grouped convolutions (``groups=M``), so member m owns channels
``[16 m, 16 m + 16)`` and no member's weights touch another's activations. It
returns ``[M, B, F]``. Three ways to run it from the same weights (``impl``):

- ``"batched"`` on CPU: :func:`uges_cli.nets.kernels.member_cnn.member_cnn`, all members
  in one autograd node with a hand-written backward (the first layer as one
  matmul on uint8 patches, grouped channels-last convolutions with fused bias and
  ReLU; see that module for why). Where this torch build lacks the oneDNN ops it
  uses, the grouped convolutions below run instead.
- ``"batched"`` elsewhere (CUDA): the grouped convolutions through autograd,
  channels-last.
- ``"loop"``: M ordinary conv stacks on the members' weight slices.

``"auto"``: batched, except float32 on CPU, which keeps the loop form (and its
numbers bit for bit). ``compute_dtype=torch.bfloat16`` runs the convolutions in
bfloat16 (weights cast per call, so gradients and Adam stay on the float32
parameters; outputs are returned as float32): on CPUs with AVX512-BF16 / AMX that
is where the speed of an image learner comes from. Timings: ``bench/bench_image_ensemble.py``.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uges_cli.nets.kernels.member_cnn import member_cnn, member_cnn_available

__all__ = ["MLPEncoder", "ConvEncoder", "make_encoder", "conv_output_shape", "IMPLS"]

IMPLS = ("auto", "batched", "loop")


class MLPEncoder(nn.Module):
    """MLP with ReLU after every layer: ``[B, in_dim] -> [B, hidden_sizes[-1]]``."""

    def __init__(self, in_dim: int, hidden_sizes: Sequence[int] = (256, 256)):
        super().__init__()
        if not hidden_sizes:
            raise ValueError("MLPEncoder needs at least one hidden layer")
        layers: list[nn.Module] = []
        last = in_dim
        for h in hidden_sizes:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        self.net = nn.Sequential(*layers)
        self.out_dim = last
        self.n_members = None

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs.float())


def conv_output_shape(obs_shape: Sequence[int], channels: int = 16, kernel: int = 5,
                      strides: Sequence[int] = (2, 2, 1, 1)) -> tuple[int, int, int]:
    """``(channels, h, w)`` after the conv stack, computed by a dummy forward."""
    h, w = int(obs_shape[1]), int(obs_shape[2])
    for s in strides:  # arithmetic check first, for a clear error on too-small images
        h, w = (h - kernel) // s + 1, (w - kernel) // s + 1
        if h < 1 or w < 1:
            raise ValueError(f"image {tuple(obs_shape)} is too small for {len(strides)} convs "
                             f"of kernel {kernel} with strides {tuple(strides)}")
    c = obs_shape[0]
    layers = []
    for s in strides:
        layers.append(nn.Conv2d(c, channels, kernel, stride=s))
        c = channels
    with torch.no_grad():
        out = nn.Sequential(*layers)(torch.zeros(1, *obs_shape))
    return tuple(out.shape[1:])  # type: ignore[return-value]


def _exporting() -> bool:
    """Whether this forward pass is being traced for an export (TorchScript, torch.export, ONNX)."""
    return bool(torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export())


class ConvEncoder(nn.Module):
    """The OffWorld authors' CNN, one copy or ``n_members`` independent copies.

    Input ``[B, C, H, W]`` uint8 (values 0..255; float input is taken on the same
    0..255 scale). Output ``[B, F]`` for ``n_members=None``, else ``[M, B, F]``,
    float32, with ``F = channels * h * w`` found by a dummy forward (any image size
    for which the four convolutions leave at least 1x1).

    ``compute_dtype`` (attribute, settable): ``None`` / ``torch.float32`` or
    ``torch.bfloat16``, the arithmetic of the convolutions (module docstring).
    """

    def __init__(self, obs_shape: Sequence[int], n_members: int | None = None,
                 channels: int = 16, kernel: int = 5, strides: Sequence[int] = (2, 2, 1, 1),
                 generator: torch.Generator | None = None, impl: str = "auto",
                 compute_dtype: torch.dtype | None = None):
        super().__init__()
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        self.impl = impl
        self.compute_dtype = compute_dtype
        if len(obs_shape) != 3:
            raise ValueError(f"ConvEncoder wants [C, H, W] images, got shape {tuple(obs_shape)}")
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.n_members = n_members
        m = 1 if n_members is None else int(n_members)
        out_c, out_h, out_w = conv_output_shape(self.obs_shape, channels, kernel, strides)
        convs = []
        in_c = self.obs_shape[0]
        for i, s in enumerate(strides):
            # Layer 0 reads the shared image, so a plain conv with m*channels outputs
            # is exactly m independent convs; later layers are grouped per member.
            convs.append(nn.Conv2d(in_c if i == 0 else m * channels, m * channels, kernel,
                                   stride=s, groups=1 if i == 0 else m))
            in_c = channels
        self.convs = nn.ModuleList(convs)
        self.channels = channels
        self.feature_shape = (out_c, out_h, out_w)
        self.out_dim = out_c * out_h * out_w
        self.reset_parameters(generator)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """PyTorch's default Conv2d init, U(+-1/sqrt(fan_in)) with the per-member fan_in,
        drawn from ``generator``."""
        for conv in self.convs:
            fan_in = conv.weight.shape[1] * conv.weight.shape[2] * conv.weight.shape[3]
            bound = 1.0 / fan_in ** 0.5
            conv.weight.uniform_(-bound, bound, generator=generator)
            conv.bias.uniform_(-bound, bound, generator=generator)

    def resolve_impl(self, device: torch.device) -> str:
        """The path ``"auto"`` takes on ``device`` (see the module docstring)."""
        if self.impl != "auto":
            return self.impl
        fp32 = self.compute_dtype in (None, torch.float32)
        return "loop" if device.type == "cpu" and fp32 else "batched"

    def _pixels(self, obs: Tensor) -> Tensor:
        """uint8 ``[B, C, H, W]`` -> pixels / 255 in the compute dtype.

        bfloat16 (and CUDA) runs channels-last, the layout oneDNN's bf16 kernels
        and cuDNN's tensor cores want; the layout change happens on the uint8
        tensor (a quarter of the bytes). float32 on CPU stays NCHW, where oneDNN's
        plain float32 convolutions are faster.
        """
        dtype = self.compute_dtype or torch.float32
        if dtype != torch.float32 or obs.device.type != "cpu":
            obs = obs.contiguous(memory_format=torch.channels_last)
        return obs.to(dtype) / 255.0

    def forward(self, obs: Tensor) -> Tensor:
        dtype = self.compute_dtype or torch.float32
        # The fused node is for training and acting here; an export (TorchScript, ONNX)
        # records the plain convolutions instead, which its tracer can follow.
        if (obs.device.type == "cpu" and len(self.convs) > 1 and not _exporting()
                and self.resolve_impl(obs.device) == "batched" and member_cnn_available(dtype)):
            out = member_cnn(obs, [c.weight for c in self.convs], [c.bias for c in self.convs],
                             self.n_members or 1, [c.stride[0] for c in self.convs], dtype)
            return out[0] if self.n_members is None else out
        x = self._pixels(obs)  # [B, C, H, W], channels-last
        dtype = x.dtype
        b = x.shape[0]
        m = self.n_members
        weights = [conv.weight.to(dtype) for conv in self.convs]  # differentiable casts
        biases = [conv.bias.to(dtype) for conv in self.convs]
        if m is not None and m > 1 and self.resolve_impl(x.device) == "loop":
            outs = []
            # member-major weight slices: [M*c, in, k, k] -> M x [c, in, k, k]
            w_m = [w.unflatten(0, (m, -1)).unbind(0) for w in weights]
            b_m = [bb.unflatten(0, (m, -1)).unbind(0) for bb in biases]
            for i in range(m):
                h = x
                for conv, w, bias in zip(self.convs, w_m, b_m):
                    h = torch.relu_(F.conv2d(h, w[i], bias[i], stride=conv.stride))
                outs.append(h.reshape(b, -1))
            return torch.stack(outs).float()  # [M, B, F]
        for conv, w, bias in zip(self.convs, weights, biases):
            # relu_ in place: the convolution's backward does not need its output
            x = torch.relu_(F.conv2d(x, w, bias, stride=conv.stride, groups=conv.groups))
        if m is None:
            return x.reshape(b, -1).float()  # [B, F]
        # [B, M*c, h, w] -> [B, M, c*h*w] -> [M, B, F]; member m owns channels m*c..m*c+c-1.
        return x.reshape(b, m, -1).transpose(0, 1).float()


def make_encoder(obs_shape: Sequence[int], *, hidden_sizes: Sequence[int] = (256, 256),
                 n_members: int | None = None, channels: int = 16, kernel: int = 5,
                 strides: Sequence[int] = (2, 2, 1, 1),
                 generator: torch.Generator | None = None, impl: str = "auto",
                 compute_dtype: torch.dtype | None = None) -> nn.Module:
    """An encoder for observations of ``obs_shape``; it has ``.out_dim`` (F) and ``.n_members``.

    Args:
        obs_shape: ``(D,)`` for state vectors, ``(C, H, W)`` for uint8 images.
        hidden_sizes: MLP layer widths for state vectors (ignored for images).
        n_members: images only: ``None`` -> one CNN ``[B, F]``; ``M`` -> M independent
            CNNs in one module, ``[M, B, F]``. (Per-member state MLPs live in
            ``nets.ensemble.VectorizedMLP``.)
        channels, kernel, strides: the CNN (defaults: the OffWorld authors').
        generator: random generator for the CNN's init.
        impl: per-member CNN only: ``"auto" | "batched" | "loop"`` (same numbers).
        compute_dtype: images only: arithmetic of the CNN (``None``: float32).
    """
    obs_shape = tuple(int(d) for d in obs_shape)
    if len(obs_shape) == 1:
        if n_members is not None:
            raise ValueError("per-member state encoders: use nets.ensemble.VectorizedMLP")
        return MLPEncoder(obs_shape[0], hidden_sizes)
    if len(obs_shape) == 3:
        return ConvEncoder(obs_shape, n_members=n_members, channels=channels, kernel=kernel,
                           strides=strides, generator=generator, impl=impl,
                           compute_dtype=compute_dtype)
    raise ValueError(f"observations must be 1-D states or [C, H, W] images, got {obs_shape}")
