"""What UGES's probe adds to a discrete-CQL training step, in one process, side by side (by hand, not CI).

    python bench/bench_probe.py [--obs 1x48x48] [--critics 10] [--quantiles 200] [--hidden 256]
                                [--batch 32] [--threads 1] [--rounds 12] [--steps 3]

One learner (``--precision auto``), stepped on fixed random batches, the variants
alternating step by step within every round (this machine's speed drifts between
processes and over minutes, so only figures from the same rounds compare):

  naive      ``update(batch)``: what every non-probing sampler costs
  kept       ``probe_q_values(batch)`` then ``update(batch)``: UGES kept its candidate, and the
             update reuses the probe's forward pass (today's code, images included)
  rejected   ``probe_q_values(candidate)`` then ``update(other batch)``: UGES turned its candidate
             down (an expert batch), so the update makes its own pass
  no-grad    ``q_values(batch)`` then ``update(batch)``: the probe as an inference pass of its own,
             which is what images did before their forward pass was kept

Reported: milliseconds per step (thread CPU time, median over rounds), each variant's
cost over naive as the median of the per-round ratios, and UGES's expected cost at
expert shares 0.1 and 0.3 (a share s of rejected steps, the rest kept).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.sampling import Uncertainty

N_ACTIONS = 4


def batch(shape: tuple[int, ...], b: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    if len(shape) == 3:
        obs = [torch.randint(0, 256, (b, *shape), dtype=torch.uint8, generator=gen) for _ in range(2)]
    else:
        obs = [torch.randn(b, *shape, generator=gen) for _ in range(2)]
    return {"obs": obs[0], "next_obs": obs[1], "actions": torch.randint(0, N_ACTIONS, (b,), generator=gen),
            "rewards": torch.rand(b, generator=gen), "terminated": torch.zeros(b)}


def probe_stats(q: torch.Tensor, actions: torch.Tensor) -> Uncertainty:
    """What UGES's probe reads from the pass: the batch means of sigma and |Q| at the data's actions."""
    qa = q.gather(-1, actions.view(1, -1, 1).expand(q.shape[0], -1, 1))[..., 0]
    sigma, q_abs = torch.stack([qa.std(dim=0, correction=0).mean(), qa.mean(dim=0).abs().mean()]).tolist()
    return Uncertainty(sigma=sigma, q_abs=q_abs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--obs", default="1x48x48", help="CxHxW (images) or D (state vectors)")
    ap.add_argument("--critics", type=int, default=10)
    ap.add_argument("--quantiles", type=int, default=200)
    ap.add_argument("--hidden", type=int, nargs="+", default=[256])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per variant and round")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    shape = tuple(int(x) for x in args.obs.split("x"))
    learner = DiscreteCQLLearner(shape, N_ACTIONS, DiscreteCQLConfig(
        n_critics=args.critics, n_quantiles=args.quantiles, hidden_sizes=tuple(args.hidden), precision="auto"))
    gen = torch.Generator().manual_seed(0)
    pool = [batch(shape, args.batch, gen) for _ in range(8)]

    def naive(b, c):
        learner.update(b)

    def kept(b, c):
        probe_stats(learner.probe_q_values(b["obs"]), b["actions"])
        learner.update(b)

    def rejected(b, c):
        probe_stats(learner.probe_q_values(c["obs"]), c["actions"])
        learner.update(b)

    def no_grad(b, c):
        probe_stats(learner.q_values(b["obs"]), b["actions"])
        learner.update(b)

    variants = {"naive": naive, "kept": kept, "rejected": rejected, "no-grad": no_grad}
    for f in variants.values():  # warm-up
        f(pool[0], pool[1])
    ms: dict[str, list[float]] = {k: [] for k in variants}
    i = 0
    for _ in range(args.rounds):
        for name, f in variants.items():
            t = time.thread_time()
            for _ in range(args.steps):
                f(pool[i % 8], pool[(i + 1) % 8])
                i += 1
            ms[name].append((time.thread_time() - t) / args.steps * 1e3)
    print(f"discrete CQL, obs {args.obs}, M = {args.critics}, {args.quantiles} quantiles, hidden {args.hidden}, "
          f"batch {args.batch}, --precision auto, --threads {args.threads}, {args.rounds} rounds x {args.steps} "
          f"steps; {os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), load average "
          f"{os.getloadavg()[0]:.1f}")
    cost = {k: statistics.median(v / n - 1 for v, n in zip(ms[k], ms["naive"])) for k in variants}
    for k in variants:
        print(f"  {k:<9} {statistics.median(ms[k]):7.1f} ms per step ({min(ms[k]):.1f}-{max(ms[k]):.1f})"
              + ("" if k == "naive" else f"   {100 * cost[k]:+.1f}% over naive"))
    for share in (0.1, 0.3):
        print(f"  UGES at an expert share of {share}: {100 * ((1 - share) * cost['kept'] + share * cost['rejected']):+.1f}%"
              f" per step (with the probe as its own pass: {100 * cost['no-grad']:+.1f}%)")


if __name__ == "__main__":
    main()
