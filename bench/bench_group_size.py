"""Training-step time per cell by group size, for CQL-SAC at CPU scale or discrete CQL on images (by hand, not CI).

    python bench/bench_group_size.py [--cell cql-sac|depth] [--sizes 1 2 4 8 16] [--rounds 6] [--threads 1]

``cql-sac``: the cell of ``recipes/halfcheetah-cpu.toml`` (17-D states, 6-D actions, M = 5
critics [128, 128], batch 128, 4 sampled actions, ``--precision auto``); ``depth``: the cell
of ``recipes/monolith-depth.toml`` (48x48 depth images, M = 10 QR-DQN critics with a CNN each,
50 quantiles, hidden [256], batch 32, ``--precision auto``). One learner trained alone with
its own ``update`` against a group (:class:`CQLSACGroup`, :class:`DiscreteCQLGroup`) of each
size, in rounds that alternate between them, on fixed random batches (no data loading, no
evaluation). Reported: the median over rounds of milliseconds per cell-step (wall clock),
and the spread. This is what the groups' ``MAX_GROUP`` is set from.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch
from bench_probe import N_ACTIONS as ACTIONS  # bench/ is on sys.path when run as a script
from bench_probe import batch as image_batch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.algos.cql_group import DiscreteCQLGroup
from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.algos.cql_sac_group import CQLSACGroup

OBS, ACT, BATCH = 17, 6, 128
IMAGE, IMAGE_BATCH = (1, 48, 48), 32
DESCRIBE = {"cql-sac": "CQL-SAC, M = 5, [128, 128], batch 128, 4 sampled actions",
            "depth": "discrete CQL on 48x48 depth, M = 10 CNNs, 50 quantiles, hidden [256], batch 32"}


def learner(cell: str, seed: int) -> CQLSACLearner | DiscreteCQLLearner:
    if cell == "depth":
        return DiscreteCQLLearner(IMAGE, ACTIONS, DiscreteCQLConfig(n_critics=10, n_quantiles=50, hidden_sizes=(256,),
                                                                    seed=seed))
    cfg = CQLSACConfig(n_critics=5, hidden_sizes=(128, 128), n_action_samples=4, seed=seed)
    return CQLSACLearner(OBS, [-1.0] * ACT, [1.0] * ACT, cfg)


def group(cell: str, size: int) -> CQLSACGroup | DiscreteCQLGroup:
    learners = [learner(cell, s) for s in range(size)]
    if cell == "depth":
        return DiscreteCQLGroup(learners, IMAGE_BATCH)
    return CQLSACGroup(learners, BATCH, [torch.Generator().manual_seed(s) for s in range(size)])


def batch(cell: str, gen: torch.Generator) -> dict[str, torch.Tensor]:
    if cell == "depth":
        return image_batch(IMAGE, IMAGE_BATCH, gen)
    return {"obs": torch.randn(BATCH, OBS, generator=gen), "actions": torch.rand(BATCH, ACT, generator=gen) * 2 - 1,
            "rewards": torch.randn(BATCH, generator=gen), "next_obs": torch.randn(BATCH, OBS, generator=gen),
            "terminated": torch.zeros(BATCH)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", choices=sorted(DESCRIBE), default="cql-sac")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    batches = [batch(args.cell, gen) for _ in range(max(16, max(args.sizes)))]
    alone = learner(args.cell, 0)
    groups = {c: group(args.cell, c) for c in args.sizes}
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
    print(f"{DESCRIBE[args.cell]}, --threads {args.threads}, {args.rounds} rounds; "
          f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), "
          f"load average {os.getloadavg()[0]:.1f}")
    ref = statistics.median(ms["alone"])
    for k, v in ms.items():
        name = "learner alone" if k == "alone" else f"group of {k}"
        med = statistics.median(v)
        print(f"{name:<15} {med:6.1f} ms per cell-step  ({min(v):.1f}-{max(v):.1f})  {ref / med:5.2f}x")


if __name__ == "__main__":
    main()
