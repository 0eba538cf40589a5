"""A Q-ensemble's large pass computed in cache-sized row chunks, with a hand-written backward.

CQL-SAC's conservative term sends ``3 n B`` sampled-action rows through each of
the M critics (7,680 rows per member at n = 10, B = 256). Through autograd every
layer then makes separate passes over ``[M, 3nB, 256]`` activations that live in
main memory (or the last-level cache): the matmul writes them, ReLU reads and
writes them, ReLU's backward reads two and writes one, the bias gradient reads
one more, and so on. On CPU those memory-bound passes, not the matmuls, are where
a step's time beyond its matmuls goes (profile with ``torch.profiler``: ReLU's
backward, copies, bias sums on ``[3nB, 256]`` blocks).

:func:`chunked_ensemble_mlp` computes the same function and the same gradients
from the same ``VectorizedMLP`` parameters, but walks each member's rows in
chunks small enough for the core's private cache: within a chunk every
elementwise step (ReLU, its mask in the backward, the bias sums, the casts of the
bf16 mode) touches data that the matmul before it has just written. Only the
post-ReLU activations go to memory once in the forward and come back once in the
backward. The arithmetic is unchanged; only the order of the row sums in the
weight gradients differs (float32 rounding).

With ``compute_dtype = torch.bfloat16`` it follows ``VectorizedMLP.forward``: the
hidden layers run in bfloat16, the last layer and the output in float32; the
weight and bias gradients are accumulated in float32 across chunks.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from uges_cli.nets.ensemble import VectorizedMLP

__all__ = ["chunked_ensemble_mlp", "default_chunk_rows", "CHUNK_BYTES"]

# Bytes of one activation block per chunk (512 KiB: a [512, 256] float32 or [1024, 256]
# bfloat16 block), so that the few blocks a chunk touches stay within a core's private
# L2 cache (and the matmuls run at their small-block rate); fewer, larger chunks would cut
# Python overhead (about 15 torch calls per chunk and member).
CHUNK_BYTES = 1 << 19


def default_chunk_rows(width: int, dtype: torch.dtype) -> int:
    """Rows per chunk for hidden layers ``width`` wide computed in ``dtype``."""
    itemsize = torch.empty((), dtype=dtype).element_size()
    return max(64, CHUNK_BYTES // (width * itemsize))


def chunked_ensemble_mlp(mlp: VectorizedMLP, x: Tensor, compute_dtype: torch.dtype | None = None,
                         chunk_rows: int | None = None) -> Tensor:
    """``VectorizedMLP.forward`` for one input shared by all members, chunk by chunk.

    Args:
        mlp: the ensemble (its parameters receive the gradients).
        x: ``[R, in]`` float32, the same rows for every member. It gets no gradient
            (it is data: states and sampled actions).
        compute_dtype: ``None``/``torch.float32``, or ``torch.bfloat16`` for the
            hidden layers.
        chunk_rows: rows per chunk (default: :func:`default_chunk_rows`).

    Returns:
        ``[M, R, out]`` float32, differentiable with respect to ``mlp``'s parameters.
    """
    if x.dim() != 2:
        raise ValueError(f"x must be [R, in] (one input for all members), got {tuple(x.shape)}")
    if len(mlp.layers) < 2:  # no hidden layer, no activations to keep in cache
        return mlp(x, compute_dtype)
    low = compute_dtype if compute_dtype not in (None, torch.float32) else None
    if chunk_rows is None:
        width = max(layer.out_features for layer in mlp.layers[:-1])
        chunk_rows = default_chunk_rows(width, low or torch.float32)
    if chunk_rows < 1:
        raise ValueError("chunk_rows must be >= 1")
    params = [p for layer in mlp.layers for p in (layer.weight, layer.bias)]
    return _ChunkedMLP.apply(x.detach().float(), int(chunk_rows), low, *params)


def _addmm_relu(x: Tensor, weight_t: Tensor, bias: Tensor) -> Tensor:
    # relu_ in place: the backward needs only the output
    return torch.addmm(bias, x, weight_t.t()).relu_()


def _onednn_linear_relu(x: Tensor, weight_t: Tensor, bias: Tensor) -> Tensor:
    # oneDNN adds the bias and applies ReLU inside the matmul (the fusion inductor uses on
    # CPU), where addmm first copies the broadcast bias into the output and relu_ makes one
    # more pass over it
    return torch.ops.mkldnn._linear_pointwise(x, weight_t, bias.view(-1), "relu", [], "")


@functools.lru_cache(maxsize=None)
def _onednn_linear_relu_works(dtype: torch.dtype) -> bool:
    """Whether this torch build has oneDNN's fused linear+ReLU and it agrees with addmm + relu."""
    try:
        g = torch.Generator().manual_seed(0)
        x, w, b = (torch.randn(*s, generator=g).to(dtype) for s in ((8, 5), (3, 5), (1, 3)))
        want = _addmm_relu(x, w, b).float()
        got = _onednn_linear_relu(x, w, b).float()
        return got.shape == want.shape and torch.allclose(got, want, rtol=1e-2, atol=1e-2)
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


def _linear_relu_for(x: Tensor):
    if x.device.type == "cpu" and torch.backends.mkldnn.is_available() and _onednn_linear_relu_works(x.dtype):
        return _onednn_linear_relu
    return _addmm_relu


def _spans(rows: int, chunk: int) -> list[tuple[int, int]]:
    return [(r0, min(rows, r0 + chunk)) for r0 in range(0, rows, chunk)]


class _ChunkedMLP(torch.autograd.Function):
    """Forward and backward of :func:`chunked_ensemble_mlp` (parameters: w0, b0, w1, b1, ...)."""

    @staticmethod
    def forward(ctx, x: Tensor, chunk: int, low: torch.dtype | None, *params: Tensor) -> Tensor:
        weights, biases = list(params[0::2]), list(params[1::2])
        n_members, rows = weights[0].shape[0], x.shape[0]
        hidden_dtype = low or torch.float32
        # hidden layers in `hidden_dtype` (cast once per call), the last layer in float32
        hw = [w.to(hidden_dtype) for w in weights[:-1]]
        hb = [b.to(hidden_dtype).unbind(0) for b in biases[:-1]]
        hw_t = [w.transpose(1, 2).contiguous().unbind(0) for w in hw]  # [out, in], nn.Linear's layout
        w_last, b_last = weights[-1].unbind(0), biases[-1].unbind(0)
        xs = x.to(hidden_dtype)
        linear_relu = _linear_relu_for(xs)
        x_chunks = [xs[r0:r1] for r0, r1 in _spans(rows, chunk)]
        # acts[m][i][c]: post-ReLU output of hidden layer i of member m on chunk c (the last
        # hidden layer's in float32, the others in `hidden_dtype`). One tensor per chunk
        # rather than views of one buffer: oneDNN's bf16 matmul with out= computes into a
        # temporary and copies it over.
        acts = []
        outs = []
        for m in range(n_members):
            member = [[] for _ in hw]
            for h in x_chunks:
                for i in range(len(hw)):
                    h = linear_relu(h, hw_t[i][m], hb[i][m])
                    member[i].append(h)
                if low:  # the last layer is float32; keep the cast for the backward instead of the bf16 copy
                    h = h.float()
                    member[-1][-1] = h
                outs.append(torch.addmm(b_last[m], h, w_last[m]))
            acts.append(member)
        ctx.low, ctx.acts, ctx.x_chunks = low, acts, x_chunks
        ctx.save_for_backward(weights[-1], *hw)
        return torch.cat(outs).view(n_members, rows, weights[-1].shape[2])

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        low, acts, x_chunks = ctx.low, ctx.acts, ctx.x_chunks
        ctx.acts = ctx.x_chunks = None  # free the activations as soon as this returns
        w_last, *hw = ctx.saved_tensors
        grad_out = grad_out.contiguous().float()
        n_members, _, out_dim = grad_out.shape
        dev = grad_out.device
        top = len(hw) - 1  # the last hidden layer
        # float32 accumulators, one per parameter, and per-member views of them
        gw = [torch.zeros(n_members, *w.shape[1:], device=dev) for w in hw] + [torch.zeros_like(w_last)]
        # hidden biases: one row per chunk (sum(out=) is one call where sum + add_ are two),
        # summed over chunks at the end
        n_chunks = len(x_chunks)
        gb_rows = [torch.empty(n_members, n_chunks, w.shape[2], device=dev) for w in hw]
        gw_m = [t.unbind(0) for t in gw]
        gb_m = [t.unbind(0) for t in gb_rows]
        # W^T made contiguous once per call, so each chunk's g @ W^T is a plain row-major matmul
        hw_t = [w.transpose(1, 2).contiguous().unbind(0) for w in hw]
        w_last_t = w_last.transpose(1, 2).contiguous().unbind(0)
        sizes = [x.shape[0] for x in x_chunks]
        for m in range(n_members):
            member = acts[m]
            for c, g in enumerate(grad_out[m].split(sizes)):  # g: [n, out]
                h_top32 = member[top][c]  # float32 in both modes
                gw_m[-1][m].addmm_(h_top32.t(), g)
                # the last hidden layer's mask and bias gradient in float32, before any cast
                gh = g * w_last_t[m] if out_dim == 1 else g @ w_last_t[m]  # [n, 1] * [1, h]: no GEMM
                gh = torch.ops.aten.threshold_backward.grad_input(gh, h_top32, 0, grad_input=gh)
                torch.sum(gh, 0, out=gb_m[top][m][c])
                if low:
                    gh = gh.to(low)
                for i in range(top, -1, -1):
                    if i < top:
                        gh = torch.ops.aten.threshold_backward(gh, member[i][c], 0)  # ReLU mask
                        torch.sum(gh, 0, out=gb_m[i][m][c])  # bf16 gh summed into float32
                    inp = member[i - 1][c] if i > 0 else x_chunks[c]
                    if low:
                        gw_m[i][m].add_(torch.mm(inp.t(), gh))  # bf16 product, float32 sum over chunks
                    else:
                        gw_m[i][m].addmm_(inp.t(), gh)
                    if i > 0:
                        gh = torch.mm(gh, hw_t[i][m])
            acts[m] = None
        gb = [rows.sum(dim=1, keepdim=True) for rows in gb_rows]
        gb.append(grad_out.sum(dim=1, keepdim=True))  # the last layer's bias: [M, 1, out] in one op
        grads: list[Tensor | None] = [None, None, None]
        for w, b in zip(gw, gb):
            grads += [w, b]
        return tuple(grads)
