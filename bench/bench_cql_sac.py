"""Gradient steps/s of uges's CQL-SAC against d3rlpy's CQL (run by hand, not in CI).

    python bench/bench_cql_sac.py [--critics 2 10] [--batch 256] [--threads 2] [--repeats 3]

Side by side in one run, on the same Minari dataset (a HalfCheetah-v5 5:1 mix of
random-policy episodes) and the same configuration (M critics, batch 256, 10
sampled actions, hidden [256, 256], d3rlpy's CQL defaults):

  uges fp32    UGES sampler + batch indexing + learner.update, all float32
  uges bf16    the same with the conservative term's sampled-action pass in bfloat16
               (``--precision bf16``; what ``auto`` picks on CPUs with AVX512-BF16/AMX)
  d3rlpy       ../shared/tools/d3rlpy-baseline --algo cql (its own venv; sampling + update)

Both sides run with --threads torch threads. Each figure is the median over
--repeats; the runs alternate so that machine noise hits all alike. Only the
ratios mean anything on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.data.replay import ReplayData
from uges_cli.runs import RunDir
from uges_cli.sampling import Threshold, make_sampler

BASELINE = Path(__file__).resolve().parents[2] / "shared" / "tools" / "d3rlpy-baseline"


def make_dataset(root: Path) -> Path:
    """A HalfCheetah-v5 5:1 mix of random-policy episodes (10 as D_SOA, 2 as D_H; 12,000 steps)."""
    run = RunDir(root)
    collect(CollectConfig(env="HalfCheetah-v5", policy="random", episodes=10, seed=0, name="soa"), run)
    collect(CollectConfig(env="HalfCheetah-v5", policy="random", episodes=2, seed=1, name="expert"), run)
    mix(MixConfig(soa="soa", expert="expert", ratio="5:1"), run)
    return run.find_dataset("mix")


def uges_steps_per_s(data: ReplayData, critics: int, batch: int, precision: str, steps: int,
                     warmup: int) -> float:
    space = data.reader.action_space
    cfg = CQLSACConfig(n_critics=critics, precision=precision, seed=0)
    learner = CQLSACLearner(data.observations.shape[1], space.low, space.high, cfg)
    sampler = make_sampler("uges", data.roles.soa, data.roles.expert, batch, 0, threshold=Threshold.parse("auto"))
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        m = learner.update(data.batch(sampler.next_batch()))
        sampler.observe(m["sigma"])
    return steps / (time.perf_counter() - t0)


def d3rlpy_steps_per_s(path: Path, critics: int, batch: int, steps: int, warmup: int, threads: int) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    out = subprocess.run(
        [str(BASELINE), str(path), "--algo", "cql", "--critics", str(critics), "--batch", str(batch),
         "--steps", str(steps), "--warmup", str(warmup)],
        capture_output=True, text=True, check=True, env=env,
    ).stdout
    rec = json.loads(out.strip().splitlines()[-1])
    assert rec["threads"] == threads, rec
    return rec["steps_per_s"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--critics", type=int, nargs="+", default=[2, 10])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=None, help="timed steps per run [default: 600 / M]")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dataset", type=Path, default=None, help="a mix made by uges; default: build one")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        path = a.dataset or make_dataset(Path(tmp))
        data = ReplayData.from_dataset(path)
        print(f"dataset {path.name}: {data.n} transitions, obs {tuple(data.observations.shape[1:])}, "
              f"actions {tuple(data.actions.shape[1:])}, torch {torch.__version__}, {a.threads} threads")
        print(f"{'M':>3} {'uges fp32':>10} {'uges bf16':>10} {'d3rlpy':>8} {'fp32/d3rlpy':>12} {'bf16/d3rlpy':>12}")
        for m in a.critics:
            steps = a.steps or max(10, 600 // m)
            warmup = max(3, steps // 10)
            res = {"fp32": [], "bf16": [], "d3rlpy": []}
            for _ in range(a.repeats):
                res["fp32"].append(uges_steps_per_s(data, m, a.batch, "fp32", steps, warmup))
                res["bf16"].append(uges_steps_per_s(data, m, a.batch, "bf16", steps, warmup))
                res["d3rlpy"].append(d3rlpy_steps_per_s(path, m, a.batch, steps, warmup, a.threads))
            med = {k: statistics.median(v) for k, v in res.items()}
            print(f"{m:>3} {med['fp32']:>10.2f} {med['bf16']:>10.2f} {med['d3rlpy']:>8.2f} "
                  f"{med['fp32'] / med['d3rlpy']:>11.2f}x {med['bf16'] / med['d3rlpy']:>11.2f}x", flush=True)
            print("    runs: " + json.dumps({k: [round(x, 2) for x in v] for k, v in res.items()}), flush=True)


if __name__ == "__main__":
    main()
