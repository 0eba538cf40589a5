"""Do bfloat16 and the chunked critic pass change CQL-SAC's learning? Same seeds, side by side.

    python bench/bench_bf16_learning.py [--dataset PATH] [--seeds 0 1 2] [--steps 2000]
        [--variants ref-fp32 fp32 ref-bf16 bf16] [...]

Without ``--dataset`` it builds the learning test's Pendulum-v1 dataset (30 episodes
of a noisy swing-up controller, tests/e2e/test_learning.py) and trains the test's
configuration. With ``--dataset`` (any continuous uges dataset, e.g. a recipe's
mix) it trains the given configuration on it. Each seed runs once per variant:

  ref-fp32   the previous implementation (``sampled_pass="autograd"``), float32
  fp32       the chunked pass (``sampled_pass="chunked"``, what ``auto`` picks on CPU at
             the paper's sizes; forced here, since at the learning test's small
             sizes ``auto`` keeps the reference), float32
  ref-bf16   the previous implementation, the sampled-action pass in bfloat16
  bf16       the chunked pass, bfloat16 (what ``--precision auto`` picks on CPUs with fast bf16)

The table shows the mean eval return over seeds along the way, each variant's
difference from ``ref-fp32``, and the seed-to-seed spread of ``ref-fp32``. The
variants differ only in how the critics' passes are computed, so a learning curve
that is "unchanged" means the differences are within that spread.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.commands.train import TrainConfig, train
from uges_cli.data.minari_write import write_dataset
from uges_cli.report.metrics_log import read_metrics
from uges_cli.rollout.core import SuccessRule, collect_episodes
from uges_cli.run.run_dir import RunDir

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "e2e"))

# variant -> (--precision, CQLSACConfig.sampled_pass)
VARIANTS = {"ref-fp32": ("fp32", "autograd"), "fp32": ("fp32", "chunked"),
            "ref-bf16": ("bf16", "autograd"), "bf16": ("bf16", "chunked")}


@contextlib.contextmanager
def sampled_pass(value: str):
    """Train with ``CQLSACConfig.sampled_pass = value`` (``uges train`` has no option for it:
    the reference implementation is kept for benchmarks, not for users)."""
    original = CQLSACLearner.__init__

    def init(self, obs_dim, action_low, action_high, config=None):
        config = dataclasses.replace(config or CQLSACConfig(), sampled_pass=value)
        original(self, obs_dim, action_low, action_high, config)

    CQLSACLearner.__init__ = init
    try:
        yield
    finally:
        CQLSACLearner.__init__ = original


def pendulum_dataset(run: RunDir) -> str:
    from test_learning import NoisySwingUp  # the learning test's behaviour policy

    env = gym.make("Pendulum-v1")
    try:
        eps = list(collect_episodes(env, NoisySwingUp(1.0), seed=0, source="soa", success_rule=SuccessRule(),
                                    episodes=30))
        write_dataset(run.dataset_path("swing"), eps, observation_space=env.observation_space,
                      action_space=env.action_space, env_spec=env.spec, algorithm_name="swing-up",
                      description="noisy swing-up controller", author="bench")
    finally:
        env.close()
    return "swing"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", type=Path, default=None)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--eval-every", type=int, default=400)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--sampler", default="naive")
    p.add_argument("--critics", type=int, default=2)
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--action-samples", type=int, default=10)
    p.add_argument("--gamma", type=float, default=0.95)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--actor-lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        run = RunDir(Path(tmp))
        dataset = str(a.dataset) if a.dataset else pendulum_dataset(run)
        curves: dict[str, list[list[float]]] = {v: [] for v in a.variants}
        steps: list[int] = []
        for seed in a.seeds:
            for variant in a.variants:
                precision, how = VARIANTS[variant]
                cfg = TrainConfig(dataset=dataset, sampler=a.sampler, steps=a.steps, seed=seed,
                                  n_critics=a.critics, hidden=a.hidden, batch_size=a.batch,
                                  n_action_samples=a.action_samples, gamma=a.gamma, lr=a.lr, actor_lr=a.actor_lr,
                                  precision=precision, eval_every=a.eval_every, eval_episodes=a.eval_episodes,
                                  checkpoint_every=a.steps, log_every=a.eval_every, name=f"{variant}-s{seed}")
                with sampled_pass(how):
                    res = train(cfg, run)
                evals = [r for r in read_metrics(res.path / "metrics.jsonl") if r["kind"] == "eval"]
                steps = [r["step"] for r in evals]
                curves[variant].append([r["return_mean"] for r in evals])
                print(f"seed {seed} {variant}: " + " ".join(f"{s}:{v:.0f}" for s, v in zip(steps, curves[variant][-1]))
                      + f"  ({res.steps_per_s:.1f} steps/s)", flush=True)
        base = a.variants[0]
        others = a.variants[1:]
        print(f"\nmean eval return over seeds {a.seeds} (dataset {dataset}); differences from {base}")
        print(f"{'step':>7} " + " ".join(f"{v:>9}" for v in a.variants) + " "
              + " ".join(f"{v + '-' + base:>18}" for v in others) + f" {'seed spread (' + base + ' std)':>28}")
        for i, s in enumerate(steps):
            mean = {v: float(np.mean([c[i] for c in curves[v]])) for v in a.variants}
            ref = [c[i] for c in curves[base]]
            spread = statistics.pstdev(ref) if len(ref) > 1 else float("nan")
            print(f"{s:>7} " + " ".join(f"{mean[v]:>9.1f}" for v in a.variants) + " "
                  + " ".join(f"{mean[v] - mean[base]:>18.1f}" for v in others) + f" {spread:>28.1f}")


if __name__ == "__main__":
    main()
