"""Discrete CQL on QR-DQN, state observations: steps/s, where the time goes, and the ceiling.

    python bench/bench_qrdqn.py [--critics 10] [--quantiles 200] [--batch 32] [--hidden 256 256]
        [--steps 100] [--repeats 5] [--threads 2]

Prints, side by side in one run:

  step        ``DiscreteCQLLearner.update`` on Monolith-sized state batches (7-D, 4 actions)
  loss        the quantile Huber loss alone, forward + backward: ``sorted`` (uges's
              default) against ``pairwise`` (the plain autograd form)
  ceiling     the step's multiply-adds (online forward + backward, target forward)
              over this CPU's float32 matmul rate measured here (a 2048^2 sgemm, best of
              5): the steps/s no implementation of the same arithmetic can pass
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.algos.qrdqn import quantile_huber_loss, quantile_midpoints


def sgemm_gflops(n: int = 2048) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def step_flops(obs_dim: int, hidden: list[int], n_out: int, members: int, batch: int) -> float:
    sizes = [obs_dim, *hidden, n_out]
    macs = sum(a * b for a, b in zip(sizes[:-1], sizes[1:])) * members * batch
    first = sizes[0] * sizes[1] * members * batch  # no input gradient for the first layer
    return 2.0 * (macs + macs + 2 * macs - first)  # target fwd + online fwd + backward


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--critics", type=int, default=10)
    p.add_argument("--quantiles", type=int, default=200)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    M, N, B = a.critics, a.quantiles, a.batch
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(4096, 7, generator=gen)
    learner = DiscreteCQLLearner((7,), 4, DiscreteCQLConfig(n_critics=M, n_quantiles=N, hidden_sizes=tuple(a.hidden)))

    def batch():
        i = torch.randint(0, 4095, (B,), generator=gen)
        return dict(obs=obs[i], next_obs=obs[i + 1], actions=torch.randint(0, 4, (B,), generator=gen),
                    rewards=torch.rand(B, generator=gen), terminated=torch.zeros(B))

    pred = (3 * torch.randn(M, B, N, generator=gen)).requires_grad_()
    target = 3 * torch.randn(M, B, N, generator=gen) + 1
    tau = quantile_midpoints(N)

    def loss(impl: str) -> None:
        quantile_huber_loss(pred, target, tau, reduction="none", impl=impl).sum().backward()

    res: dict[str, list[float]] = {"step": [], "sorted": [], "pairwise": [], "peak": []}
    for _ in range(a.repeats):  # interleaved, so machine noise hits all alike
        for _ in range(5):
            learner.update(batch())
        t = time.perf_counter()
        for _ in range(a.steps):
            learner.update(batch())
        res["step"].append((time.perf_counter() - t) / a.steps * 1e3)
        for impl, reps in (("sorted", 20), ("pairwise", 2)):
            loss(impl)
            t = time.perf_counter()
            for _ in range(reps):
                loss(impl)
            res[impl].append((time.perf_counter() - t) / reps * 1e3)
        res["peak"].append(sgemm_gflops())
    med = {k: statistics.median(v) for k, v in res.items()}
    flops = step_flops(7, a.hidden, 4 * N, M, B)
    print(f"torch {torch.__version__}, {a.threads} threads; M={M}, N={N}, B={B}, hidden {a.hidden}; "
          f"medians over {a.repeats} interleaved repeats (min-max)")
    print(f"  step             {med['step']:8.2f} ms  ({min(res['step']):.2f}-{max(res['step']):.2f})  "
          f"= {1e3 / med['step']:.1f} steps/s")
    for k in ("sorted", "pairwise"):
        print(f"  loss {k:<9}    {med[k]:8.2f} ms  ({min(res[k]):.2f}-{max(res[k]):.2f})")
    print(f"  pairwise/sorted  {med['pairwise'] / med['sorted']:8.1f}x")
    print(f"  sgemm peak       {med['peak']:8.1f} GFLOP/s ({min(res['peak']):.0f}-{max(res['peak']):.0f})")
    print(f"  step arithmetic  {flops / 1e9:8.3f} GFLOP -> ceiling {med['peak'] * 1e9 / flops:.0f} steps/s "
          f"(the step now reaches {100 * flops / (med['step'] * 1e-3) / (med['peak'] * 1e9):.0f}% of it)")


if __name__ == "__main__":
    main()
