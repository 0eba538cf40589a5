"""Where a discrete-CQL step on images spends its time: the ceiling on what fusing image cells could buy (by hand).

    python bench/profile_image_step.py [--obs 1x48x48] [--critics 10] [--quantiles 200] [--hidden 256]
                                       [--batch 32] [--threads 1] [--steps 20]

One learner (``--precision auto``) stepped on fixed random batches under ``torch.profiler``.
Fused cells remove what happens between the operators (Python, dispatch, one process per cell);
they do not remove the operators' own work, since a group runs the same arithmetic for each cell.
So the share of a step's wall time spent outside the operators bounds the speed-up fusion can
give: a step with 10% outside the operators can run at most 1/(1 - 0.1) = 1.11x faster fused.

Reported: milliseconds per step (wall), the operators' self time per step by kind (convolutions
including the first layer's matmul, the heads' matmuls, the rest) and calls per step, and two
bounds: the time outside the operators gone, and everything but the convolutions and matmuls gone.
"""

from __future__ import annotations

import argparse
import collections
import platform
import time

import torch
from bench_probe import N_ACTIONS, batch  # bench/ is on sys.path when run as a script
from torch.profiler import ProfilerActivity, profile

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner

#: Operator names by kind (``mkldnn::_linear_pointwise`` is the image's first layer as one matmul).
CONV = ("convolution", "mkldnn")
MATMUL = ("aten::mm", "aten::bmm", "aten::baddbmm", "aten::addmm", "aten::linear")


def kind(name: str) -> str:
    """An operator's kind for the table."""
    if any(s in name for s in CONV):
        return "convolutions"
    if any(name == s for s in MATMUL):
        return "head matmuls"
    return "other operators"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--obs", default="1x48x48")
    ap.add_argument("--critics", type=int, default=10)
    ap.add_argument("--quantiles", type=int, default=200)
    ap.add_argument("--hidden", type=int, nargs="+", default=[256])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    shape = tuple(int(x) for x in args.obs.split("x"))
    learner = DiscreteCQLLearner(shape, N_ACTIONS, DiscreteCQLConfig(n_critics=args.critics, n_quantiles=args.quantiles,
                                                              hidden_sizes=tuple(args.hidden), seed=0))
    gen = torch.Generator().manual_seed(1)
    batches = [batch(shape, args.batch, gen) for _ in range(args.steps + 5)]
    for b in batches[:5]:  # warm-up: allocator, oneDNN primitives
        learner.update(b)
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for b in batches[5:]:
            learner.update(b)
    wall = (time.perf_counter() - t0) / args.steps * 1e3
    by_kind: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()
    for event in prof.key_averages():
        by_kind[kind(event.key)] += event.self_cpu_time_total / 1e3 / args.steps
        calls[kind(event.key)] += event.count / args.steps
    inside = sum(by_kind.values())
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s); "
          f"obs {args.obs}, M = {args.critics}, {args.quantiles} quantiles, hidden {args.hidden}, batch {args.batch}")
    print(f"step: {wall:.1f} ms wall under the profiler (which adds its own cost to every operator)")
    for name, ms in by_kind.most_common():
        print(f"  {name:16s} {ms:6.1f} ms  {100 * ms / wall:5.1f}%  ({calls[name]:.0f} calls per step)")
    outside = max(wall - inside, 0.0)
    print(f"  outside operators {outside:5.1f} ms  {100 * outside / wall:5.1f}%")
    # Fusing cannot remove the convolutions' and matmuls' work; at best it removes everything else.
    kept = by_kind["convolutions"] + by_kind["head matmuls"]
    print(f"fused, at most {wall / max(wall - outside, 1e-9):.2f}x if only the time outside the operators goes, "
          f"{wall / max(kept, 1e-9):.2f}x if every other operator went too")


if __name__ == "__main__":
    main()
