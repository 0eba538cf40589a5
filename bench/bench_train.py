"""Gradient steps/s of uges's discrete CQL against d3rlpy's DiscreteCQL (run by hand, not in CI).

    python bench/bench_train.py [--critics 1 10] [--quantiles 200] [--batch 32] [--steps 300]

Side by side in one run, on the same Minari dataset and the same configuration
(M critics, N quantiles, batch B, hidden [256, 256], 4 actions, Monolith `state`):

  uges naive   sampler + batch indexing + learner.update, the training loop's hot path
  uges uges    the same with the UGES sampler (sigma comes from the update's forward pass)
  d3rlpy       ../shared/tools/d3rlpy-baseline (its own venv; sampling + update timed)

Each figure is the median over --repeats; the uges and d3rlpy runs alternate so that
machine noise hits both alike. Only the ratios mean anything on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.data.replay import ReplayData
from uges_cli.run.run_dir import RunDir
from uges_cli.sampling import Threshold, make_sampler

BASELINE = Path(__file__).resolve().parents[2] / "shared" / "tools" / "d3rlpy-baseline"


def make_dataset(root: Path) -> Path:
    """A Monolith `state` 5:1 mix: random-policy episodes as D_SOA, scripted as D_H."""
    run = RunDir(root)
    collect(CollectConfig(policy="random", episodes=400, seed=0), run)
    collect(CollectConfig(policy="scripted", episodes=40, seed=1), run)
    mix(MixConfig(soa="random", expert="scripted", ratio="5:1"), run)
    return run.find_dataset("mix")


def uges_steps_per_s(data: ReplayData, sampler_name: str, critics: int, quantiles: int, batch: int,
                     steps: int, warmup: int) -> float:
    cfg = DiscreteCQLConfig(n_critics=critics, n_quantiles=quantiles, hidden_sizes=(256, 256), seed=0)
    learner = DiscreteCQLLearner(tuple(data.observations.shape[1:]), 4, cfg)
    sampler = make_sampler(sampler_name, data.roles.soa, data.roles.expert, batch, 0, threshold=Threshold.parse("auto"))
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        m = learner.update(data.batch(sampler.next_batch()))
        sampler.observe(m["sigma"])
    return steps / (time.perf_counter() - t0)


def d3rlpy_steps_per_s(path: Path, critics: int, quantiles: int, batch: int, steps: int, warmup: int) -> float:
    out = subprocess.run(
        [str(BASELINE), str(path), "--algo", "discrete-cql", "--critics", str(critics), "--quantiles",
         str(quantiles), "--batch", str(batch), "--steps", str(steps), "--warmup", str(warmup)],
        capture_output=True, text=True, check=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])["steps_per_s"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--critics", type=int, nargs="+", default=[1, 10])
    p.add_argument("--quantiles", type=int, default=200)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dataset", type=Path, default=None, help="a mix made by uges; default: build one")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = a.dataset or make_dataset(Path(tmp))
        data = ReplayData.from_dataset(path)
        print(f"dataset {path.name}: {data.n} transitions, obs {tuple(data.observations.shape[1:])}, "
              f"torch {torch.__version__}, {torch.get_num_threads()} threads")
        print(f"{'M':>3} {'uges naive':>11} {'uges uges':>10} {'d3rlpy':>8} {'naive/d3rlpy':>13} {'uges overhead':>14}")
        for m in a.critics:
            res = {"naive": [], "uges": [], "d3rlpy": []}
            for _ in range(a.repeats):
                res["naive"].append(uges_steps_per_s(data, "naive", m, a.quantiles, a.batch, a.steps, a.warmup))
                res["uges"].append(uges_steps_per_s(data, "uges", m, a.quantiles, a.batch, a.steps, a.warmup))
                res["d3rlpy"].append(d3rlpy_steps_per_s(path, m, a.quantiles, a.batch, a.steps, a.warmup))
            med = {k: statistics.median(v) for k, v in res.items()}
            print(f"{m:>3} {med['naive']:>11.1f} {med['uges']:>10.1f} {med['d3rlpy']:>8.1f} "
                  f"{med['naive'] / med['d3rlpy']:>12.2f}x {100 * (med['naive'] / med['uges'] - 1):>13.1f}%",
                  flush=True)


if __name__ == "__main__":
    main()
