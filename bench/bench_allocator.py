"""glibc's default malloc thresholds against uges's (``uges_cli.nets.kernels.allocator``), per learner step.

    python bench/bench_allocator.py [--steps 100] [--repeats 3] [--threads 1]
                                    [--learners qrdqn image cql-sac]

Each figure comes from a fresh process (the thresholds are process-wide and
cannot be put back), alternating ``default`` and ``uges`` so that a machine's
slow spells hit both alike. Learners, at the sizes the issue names:

  qrdqn     discrete CQL on QR-DQN critics, state observations (7-D, 4 actions):
            M = 10, 200 quantiles, hidden [256, 256], batch 32
  image     the same on 1x48x48 uint8 images, one CNN per member, 50 quantiles,
            hidden [256], precision auto
  cql-sac   CQL-SAC, M = 10, hidden [256, 256], batch 256, 17-D observations,
            6-D actions (HalfCheetah's sizes), precision auto

Prints, per learner and setting, the median of steps/s (thread CPU time with
``--threads 1``, else wall time), minor page faults per step and peak RSS, and
whether both settings gave the same parameters after the same steps (they must).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

CHILD = r"""
import hashlib, json, resource, sys, time
args = json.loads(sys.argv[1])
if args["setting"] == "uges":
    from uges_cli.nets.kernels.allocator import keep_freed_memory
    assert keep_freed_memory(), "mallopt refused"
import numpy as np, torch
torch.set_num_threads(args["threads"])
clock = time.thread_time if args["threads"] == 1 else time.perf_counter
torch.manual_seed(0)
gen = torch.Generator().manual_seed(0)
kind = args["learner"]
if kind == "cql-sac":
    from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
    learner = CQLSACLearner(17, [-1.0] * 6, [1.0] * 6, CQLSACConfig(n_critics=10, seed=0))
    B = 256
    def batch():
        return dict(obs=torch.randn(B, 17, generator=gen), actions=torch.rand(B, 6, generator=gen) * 2 - 1,
                    rewards=torch.randn(B, generator=gen), next_obs=torch.randn(B, 17, generator=gen),
                    terminated=torch.zeros(B))
else:
    from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
    B = 32
    if kind == "image":
        shape = (1, 48, 48)
        cfg = DiscreteCQLConfig(n_critics=10, n_quantiles=50, hidden_sizes=(256,), seed=0)
        frames = torch.randint(0, 256, (512, *shape), dtype=torch.uint8, generator=gen)
    else:
        shape = (7,)
        cfg = DiscreteCQLConfig(n_critics=10, n_quantiles=200, hidden_sizes=(256, 256), seed=0)
        frames = torch.randn(512, *shape, generator=gen)
    learner = DiscreteCQLLearner(shape, 4, cfg)
    def batch():
        i = torch.randint(0, 511, (B,), generator=gen)
        return dict(obs=frames[i], next_obs=frames[i + 1], actions=torch.randint(0, 4, (B,), generator=gen),
                    rewards=torch.rand(B, generator=gen), terminated=torch.zeros(B))
batches = [batch() for _ in range(args["warmup"] + args["steps"])]
for b in batches[:args["warmup"]]:
    learner.update(b)
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
t0 = clock()
for b in batches[args["warmup"]:]:
    learner.update(b)
dt = clock() - t0
ru = resource.getrusage(resource.RUSAGE_SELF)
modules = [learner.critic] + ([learner.actor] if hasattr(learner, "actor") else [])
h = hashlib.sha256()
for m in modules:
    for p in m.parameters():
        h.update(p.detach().float().contiguous().numpy().tobytes())
print(json.dumps(dict(steps_s=args["steps"] / dt, faults=(ru.ru_minflt - r0) / args["steps"],
                      rss_mb=ru.ru_maxrss / 1024, params=h.hexdigest())))
"""


def child(learner: str, setting: str, a: argparse.Namespace) -> dict:
    spec = json.dumps(dict(learner=learner, setting=setting, steps=a.steps, warmup=a.warmup, threads=a.threads))
    out = subprocess.run([sys.executable, "-c", CHILD, spec], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{learner} / {setting} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--learners", nargs="+", default=["qrdqn", "image", "cql-sac"],
                   choices=["qrdqn", "image", "cql-sac"])
    a = p.parse_args()
    clock = "thread CPU time" if a.threads == 1 else "wall time"
    print(f"{a.steps} steps after {a.warmup} of warm-up, {a.threads} torch thread(s), steps/s by {clock}; "
          f"medians of {a.repeats} fresh processes per setting, alternating")
    print(f"{'learner':<9} {'setting':<8} {'steps/s':>8} {'min-max':>13} {'faults/step':>12} {'peak RSS':>9}  ratio")
    for learner in a.learners:
        runs: dict[str, list[dict]] = {"default": [], "uges": []}
        for _ in range(a.repeats):
            for setting in runs:
                runs[setting].append(child(learner, setting, a))
        med = {s: statistics.median(r["steps_s"] for r in rs) for s, rs in runs.items()}
        for setting, rs in runs.items():
            speeds = [r["steps_s"] for r in rs]
            ratio = med[setting] / med["default"]
            print(f"{learner:<9} {setting:<8} {med[setting]:8.1f} {min(speeds):6.1f}-{max(speeds):<6.1f} "
                  f"{statistics.median(r['faults'] for r in rs):12.0f} "
                  f"{max(r['rss_mb'] for r in rs):7.0f}MB  {ratio:.2f}x")
        digests = {r["params"] for rs in runs.values() for r in rs}
        print(f"{learner:<9} parameters after {a.steps + a.warmup} steps identical in every process: "
              f"{'yes' if len(digests) == 1 else 'NO'}")


if __name__ == "__main__":
    main()
