"""Training-step time per cell by group size, for CQL-SAC at CPU scale (by hand, not CI).

    python bench/bench_group_size.py [--sizes 1 2 4 8 16] [--rounds 6] [--threads 1]

The cell of ``recipes/halfcheetah-cpu.toml`` (17-D states, 6-D actions, M = 5 critics
[128, 128], batch 128, 4 sampled actions, ``--precision auto``): one learner trained
alone with :meth:`CQLSACLearner.update` (as online SAC and the paper-scale cells train)
against :class:`CQLSACGroup` of each size, in rounds that alternate between them, on
fixed random batches (no data loading, no evaluation). Reported: the median over rounds
of milliseconds per cell-step, and the spread. This is what ``MAX_GROUP`` is set from.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.algos.cql_sac_group import CQLSACGroup

OBS, ACT, BATCH = 17, 6, 128


def learner(seed: int) -> CQLSACLearner:
    cfg = CQLSACConfig(n_critics=5, hidden_sizes=(128, 128), n_action_samples=4, seed=seed)
    return CQLSACLearner(OBS, [-1.0] * ACT, [1.0] * ACT, cfg)


def batch(gen: torch.Generator) -> dict[str, torch.Tensor]:
    return {"obs": torch.randn(BATCH, OBS, generator=gen), "actions": torch.rand(BATCH, ACT, generator=gen) * 2 - 1,
            "rewards": torch.randn(BATCH, generator=gen), "next_obs": torch.randn(BATCH, OBS, generator=gen),
            "terminated": torch.zeros(BATCH)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    batches = [batch(gen) for _ in range(max(16, max(args.sizes)))]
    alone = learner(0)
    groups = {c: CQLSACGroup([learner(s) for s in range(c)], BATCH, [torch.Generator().manual_seed(s) for s in range(c)])
              for c in args.sizes}
    for _ in range(2):  # warm-up: allocations, first-call dispatch
        alone.update(batches[0])
        for c, g in groups.items():
            g.update(list(range(c)), batches[:c])
    ms: dict[object, list[float]] = {"alone": [], **{c: [] for c in groups}}
    for _ in range(args.rounds):
        t = time.perf_counter()
        for b in batches[:16]:
            alone.update(b)
        ms["alone"].append((time.perf_counter() - t) / 16 * 1e3)
        for c, g in groups.items():
            steps = max(2, 16 // c)
            t = time.perf_counter()
            for _ in range(steps):
                g.update(list(range(c)), batches[:c])
            ms[c].append((time.perf_counter() - t) / steps / c * 1e3)
    print(f"CQL-SAC, M = 5, [128, 128], batch 128, 4 sampled actions, --threads {args.threads}, {args.rounds} rounds; "
          f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), "
          f"load average {os.getloadavg()[0]:.1f}")
    ref = statistics.median(ms["alone"])
    for k, v in ms.items():
        name = "learner alone" if k == "alone" else f"group of {k}"
        med = statistics.median(v)
        print(f"{name:<15} {med:6.1f} ms per cell-step  ({min(v):.1f}-{max(v):.1f})  {ref / med:5.2f}x")


if __name__ == "__main__":
    main()
