"""Does bfloat16 in CQL-SAC's sampled-action pass change learning? fp32 against bf16, same seeds.

    python bench/bench_bf16_learning.py [--dataset PATH] [--seeds 0 1 2] [--steps 2000] [...]

Without ``--dataset`` it builds the learning test's Pendulum-v1 dataset (30 episodes
of a noisy swing-up controller, tests/e2e/test_learning.py) and trains the test's
configuration. With ``--dataset`` (any continuous uges dataset, e.g. a recipe's
mix) it trains the given configuration on it. Each seed runs once with
``--precision fp32`` and once with ``--precision bf16``; the table shows the eval
returns along the way and the mean over seeds. The two columns differ only in the
arithmetic of the conservative term's sampled actions, so a learning curve that
is "unchanged" means the difference is within the seed-to-seed spread.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from uges_cli.commands.train import TrainConfig, train
from uges_cli.metrics_log import read_metrics
from uges_cli.data.minari_io import write_dataset
from uges_cli.rollout import SuccessRule, collect_episodes
from uges_cli.runs import RunDir

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "e2e"))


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
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        run = RunDir(Path(tmp))
        dataset = str(a.dataset) if a.dataset else pendulum_dataset(run)
        curves: dict[str, list[list[float]]] = {"fp32": [], "bf16": []}
        steps: list[int] = []
        for seed in a.seeds:
            for precision in ("fp32", "bf16"):
                cfg = TrainConfig(dataset=dataset, sampler=a.sampler, steps=a.steps, seed=seed,
                                  n_critics=a.critics, hidden=a.hidden, batch_size=a.batch,
                                  n_action_samples=a.action_samples, gamma=a.gamma, lr=a.lr, actor_lr=a.actor_lr,
                                  precision=precision, eval_every=a.eval_every, eval_episodes=a.eval_episodes,
                                  checkpoint_every=a.steps, log_every=a.eval_every, name=f"{precision}-s{seed}")
                res = train(cfg, run)
                evals = [r for r in read_metrics(res.path / "metrics.jsonl") if r["kind"] == "eval"]
                steps = [r["step"] for r in evals]
                curves[precision].append([r["return_mean"] for r in evals])
                print(f"seed {seed} {precision}: " + " ".join(f"{s}:{v:.0f}" for s, v in zip(steps, curves[precision][-1]))
                      + f"  ({res.steps_per_s:.1f} steps/s)", flush=True)
        print(f"\nmean eval return over seeds {a.seeds} (dataset {dataset})")
        print(f"{'step':>7} {'fp32':>9} {'bf16':>9} {'bf16-fp32':>10} {'seed spread (fp32 std)':>24}")
        for i, s in enumerate(steps):
            f = [c[i] for c in curves["fp32"]]
            b = [c[i] for c in curves["bf16"]]
            spread = statistics.pstdev(f) if len(f) > 1 else float("nan")
            print(f"{s:>7} {np.mean(f):>9.1f} {np.mean(b):>9.1f} {np.mean(b) - np.mean(f):>10.1f} {spread:>24.1f}")


if __name__ == "__main__":
    main()
