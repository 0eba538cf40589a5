"""Discrete CQL on QR-DQN, state observations: steps/s against the previous code, and the ceiling.

    python bench/bench_qrdqn.py [--critics 10] [--quantiles 200] [--batch 32] [--hidden 256 256]
        [--steps 50] [--repeats 5] [--threads 1]

Prints, side by side in one run (interleaved repeats; medians, min-max):

  step            ``DiscreteCQLLearner.update`` on Monolith-sized state batches (7-D, 4 actions)
  step, before    the same with the previous sort of the quantile loss's targets (torch's
                  ``sort``), kept here as the reference; same bits
  UGES step       the probe of a candidate batch, then the update on it: now the update
                  reuses the probe's forward pass; before, it ran its own
  would change numerics (measured, not used by uges): the hidden layers in bfloat16, and
                  the quantile loss in float32 instead of float64
  loss            the quantile Huber loss alone, forward + backward: ``sorted`` (now, and
                  before) against ``pairwise`` (the plain autograd form)
  ceiling         (a) the step's multiply-adds over this CPU's float32 rate on a 2048^2 sgemm;
                  (b) the same matmuls at the step's own shapes (M bmm's of 32 rows), timed
                  alone; (c) the bytes the step must move (weights read three times,
                  gradients written, Adam's read-modify-write of parameters and moments)
                  over the copy rate measured here

With ``--threads 1`` (``uges train``'s default) times are the thread's CPU time, which
a machine loaded by other jobs inflates less than wall time; with more threads, wall time.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import statistics
import time

import torch

from uges_cli.algos import qrdqn
from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.algos.qrdqn import quantile_huber_loss, quantile_midpoints
from uges_cli.nets.ensemble import VectorizedMLP


def before():
    """The previous quantile loss: torch's sort of the targets (the fallback path; same bits)."""
    return patched("_fast_sort_applies", lambda p, shift: False)


def float32_loss():
    """``_sorted_loss_and_grads`` with float32 arithmetic instead of float64 (changes numerics)."""
    src = inspect.getsource(qrdqn._sorted_loss_and_grads)
    f32 = src.replace(".double()", ".float()").replace("torch.float64", "torch.float32")
    assert f32.count(".float()") == 3 and "torch.float64" not in f32
    namespace = dict(vars(qrdqn))
    exec(compile(f32, "<float32 sorted loss>", "exec"), namespace)
    return namespace["_sorted_loss_and_grads"]


@contextlib.contextmanager
def patched(name, value):
    saved = getattr(qrdqn, name)
    setattr(qrdqn, name, value)
    try:
        yield
    finally:
        setattr(qrdqn, name, saved)


def bf16_hidden(learner: DiscreteCQLLearner) -> DiscreteCQLLearner:
    """Run the member MLPs' hidden layers in bfloat16 (changes numerics)."""
    for net in (learner.critic, learner.target):
        net.mlp.forward = functools.partial(VectorizedMLP.forward, net.mlp,
                                            compute_dtype=torch.bfloat16)
    return learner


def layer_shapes(obs_dim, hidden, n_out):
    sizes = [obs_dim, *hidden, n_out]
    return list(zip(sizes[:-1], sizes[1:]))


def step_flops(obs_dim: int, hidden: list[int], n_out: int, members: int, batch: int) -> float:
    macs = sum(a * b for a, b in layer_shapes(obs_dim, hidden, n_out)) * members * batch
    first = obs_dim * hidden[0] * members * batch  # no input gradient for the first layer
    return 2.0 * (macs + macs + 2 * macs - first)  # target fwd + online fwd + backward


def step_bytes(n_params: int) -> float:
    """Bytes that any implementation of the step moves at least (float32): the weights read by
    the target forward, the online forward and the backward, the gradient written, and Adam's
    read of parameter, gradient and two moments and write of parameter and moments."""
    return 4.0 * n_params * (3 + 1 + 4 + 3)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--critics", type=int, default=10)
    p.add_argument("--quantiles", type=int, default=200)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    clock = time.thread_time if a.threads == 1 else time.perf_counter
    M, N, B = a.critics, a.quantiles, a.batch
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(4096, 7, generator=gen)
    cfg = DiscreteCQLConfig(n_critics=M, n_quantiles=N, hidden_sizes=tuple(a.hidden))
    learners = {k: DiscreteCQLLearner((7,), 4, cfg) for k in
                ("now", "before", "uges now", "uges before", "bf16", "f32 loss")}
    bf16_hidden(learners["bf16"])
    loss_f32 = float32_loss()
    batches = []
    for _ in range(a.steps):
        i = torch.randint(0, 4095, (B,), generator=gen)
        batches.append(dict(obs=obs[i], next_obs=obs[i + 1], actions=torch.randint(0, 4, (B,), generator=gen),
                            rewards=torch.rand(B, generator=gen), terminated=torch.zeros(B)))

    def step(name: str, b: dict) -> None:
        learner = learners[name]
        if name == "uges now":
            learner.probe_q_values(b["obs"])
        elif name == "uges before":
            learner.q_values(b["obs"])
        learner.update(b)

    variants = {  # name in the output: (learner, context)
        "step": ("now", contextlib.nullcontext),
        "step, before": ("before", before),
        "UGES step": ("uges now", contextlib.nullcontext),
        "UGES step, before": ("uges before", before),
        "step, bf16 hidden layers": ("bf16", contextlib.nullcontext),
        "step, float32 loss": ("f32 loss", lambda: patched("_sorted_loss_and_grads", loss_f32)),
    }

    pred = (3 * torch.randn(M, B, N, generator=gen)).requires_grad_()
    target = 3 * torch.randn(M, B, N, generator=gen) + 1
    tau = quantile_midpoints(N)

    def loss(impl: str, ctx=contextlib.nullcontext) -> None:
        with ctx():
            quantile_huber_loss(pred, target, tau, reduction="none", impl=impl).sum().backward()

    losses = {
        "sorted": lambda: loss("sorted"),
        "sorted, before": lambda: loss("sorted", before),
        "pairwise": lambda: loss("pairwise"),
    }
    mm = matmul_shapes(M, B, layer_shapes(7, a.hidden, 4 * N))

    res: dict[str, list[float]] = {k: [] for k in [*variants, *losses, "matmuls", "peak", "copy"]}
    for b in batches[:5]:  # warm-up
        for name, ctx in variants.values():
            with ctx():
                step(name, b)
    for _ in range(a.repeats):
        # Every variant steps on the same batch in turn, one step at a time: on a machine shared
        # with other jobs, slow spells then hit all variants alike.
        times = {k: 0.0 for k in variants}
        for b in batches:
            for k, (name, ctx) in variants.items():
                with ctx():
                    t = clock()
                    step(name, b)
                    times[k] += clock() - t
        for k, v in times.items():
            res[k].append(v / a.steps * 1e3)
        for k, f in losses.items():
            reps = 2 if k == "pairwise" else 10
            f()
            t = clock()
            for _ in range(reps):
                f()
            res[k].append((clock() - t) / reps * 1e3)
        res["matmuls"].append(time_matmuls(mm, clock) * 1e3)
        res["peak"].append(sgemm_gflops(clock))
        res["copy"].append(copy_gbs(sum(x.numel() for x in learners["now"].critic.parameters()), clock))

    med = {k: statistics.median(v) for k, v in res.items()}
    span = {k: f"({min(v):.2f}-{max(v):.2f})" for k, v in res.items()}
    n_params = sum(x.numel() for x in learners["now"].critic.parameters())
    flops, nbytes = step_flops(7, a.hidden, 4 * N, M, B), step_bytes(n_params)
    kind = "thread CPU time" if a.threads == 1 else "wall time"
    print(f"torch {torch.__version__}, {a.threads} thread(s), {kind}; M={M}, N={N}, B={B}, hidden {a.hidden}; "
          f"medians over {a.repeats} interleaved repeats (min-max)")
    for k in variants:
        if k == "step, bf16 hidden layers":
            print("  would change numerics (measured only; uges does not do this):")
        print(f"  {k:<26} {med[k]:8.2f} ms {span[k]:<15} = {1e3 / med[k]:6.1f} steps/s")
    print(f"  step: now / before        {med['step, before'] / med['step']:8.2f}x")
    print(f"  UGES step: now / before   {med['UGES step, before'] / med['UGES step']:8.2f}x")
    for k in ("step, bf16 hidden layers", "step, float32 loss"):
        print(f"  {k} / step {med['step'] / med[k]:6.2f}x  (would change numerics)")
    for k in losses:
        print(f"  loss {k:<21} {med[k]:8.2f} ms {span[k]}")
    print(f"  loss: before / now        {med['sorted, before'] / med['sorted']:8.2f}x; "
          f"pairwise / now {med['pairwise'] / med['sorted']:.1f}x")
    print(f"  ceiling (a): {flops / 1e9:.3f} GFLOP per step at the sgemm peak {med['peak']:.1f} GFLOP/s "
          f"{span['peak']}: {med['peak'] * 1e9 / flops:.0f} steps/s")
    print(f"  ceiling (b): the step's matmuls alone at its shapes take {med['matmuls']:.2f} ms "
          f"{span['matmuls']} ({flops / (med['matmuls'] * 1e-3) / 1e9:.1f} GFLOP/s): "
          f"{1e3 / med['matmuls']:.0f} steps/s")
    print(f"  ceiling (c): {nbytes / 1e6:.0f} MB per step ({n_params / 1e6:.2f} M parameters) at the copy rate "
          f"{med['copy']:.1f} GB/s {span['copy']}: {med['copy'] * 1e9 / nbytes:.0f} steps/s")
    floor = med["matmuls"] + nbytes / (med["copy"] * 1e9) * 1e3 * (7 / 11)  # Adam's share of the bytes
    print(f"  (b) + Adam's bytes: {floor:.2f} ms = {1e3 / floor:.0f} steps/s; the step reaches "
          f"{100 * floor / med['step']:.0f}% of that")


def matmul_shapes(members, batch, layers):
    """The step's matmuls: forward (target and online), input and weight gradients."""
    out = []
    for i, (fan_in, fan_out) in enumerate(layers):
        x, w, bias = torch.randn(members, batch, fan_in), torch.randn(members, fan_in, fan_out), \
            torch.randn(members, 1, fan_out)
        g = torch.randn(members, batch, fan_out)
        out += [lambda x=x, w=w, bias=bias: torch.baddbmm(bias, x, w)] * 2
        if i > 0:
            out.append(lambda g=g, w=w: torch.bmm(g, w.transpose(1, 2)))
        out.append(lambda x=x, g=g: torch.bmm(x.transpose(1, 2), g))
    return out


def time_matmuls(fs, clock, reps: int = 20) -> float:
    for f in fs:
        f()
    t = clock()
    for _ in range(reps):
        for f in fs:
            f()
    return (clock() - t) / reps


def sgemm_gflops(clock, n: int = 2048) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(5):
        t = clock()
        a @ b
        best = min(best, clock() - t)
    return 2 * n ** 3 / best / 1e9


def copy_gbs(n: int, clock) -> float:
    """Read + write rate of a float32 copy of ``n`` elements, best of 5."""
    x, y = torch.randn(n), torch.empty(n)
    y.copy_(x)
    best = float("inf")
    for _ in range(5):
        t = clock()
        for _ in range(10):
            y.copy_(x)
        best = min(best, (clock() - t) / 10)
    return 8 * n / best / 1e9


if __name__ == "__main__":
    main()
