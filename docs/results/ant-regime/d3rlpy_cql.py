"""d3rlpy's CQL on the Ant regime's D_SOA: is a CQL-SAC that never walks uges's, or CQL's at this scale?

    # in the venv of `pip install "uges[d3rlpy]"` (d3rlpy 2.8 pins gymnasium 1.0.0):
    python docs/results/ant-regime/d3rlpy_cql.py runs/ant-regime [--seeds 0 1 2] [--alpha 5]

d3rlpy's own CQL (``CQLConfig``: its defaults for learning rates, temperature, Lagrange threshold 10
and discount) at the CPU scale of ``recipes/ant-regime.toml``: 5 critics, encoders [128, 128],
batch 128, 4 sampled actions, the CQL weight ``--alpha``; trained 5,000 steps on the whole D_SOA
pool (``RUN/datasets/soa-v0``: 75 trajectories, three times what a soa-only cell reads, so a
generous test), through uges's d3rlpy bridge. Every 1,000 steps its deterministic policy plays 10
episodes of Ant-v5 (contact forces out of the observation, as the recipe's env). Prints one line
per evaluation and a Markdown table of mean returns by step.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import d3rlpy
import gymnasium as gym

from uges_cli.data.d3rlpy_bridge import to_d3rlpy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--alpha", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()
    agent = json.loads((args.run / "agents" / "sac" / "agent.json").read_text())
    dataset = to_d3rlpy(args.run / "datasets" / "soa-v0")
    encoder = d3rlpy.models.VectorEncoderFactory([128, 128])
    returns: dict[int, list[float]] = {}
    for seed in args.seeds:
        d3rlpy.seed(seed)
        env = gym.make(agent["env_id"], **agent["env_options"])
        env.reset(seed=10_000 + seed)
        cql = d3rlpy.algos.CQLConfig(batch_size=128, n_action_samples=4, conservative_weight=args.alpha,
                                     n_critics=5, actor_encoder_factory=encoder,
                                     critic_encoder_factory=encoder).create(device="cpu:0")
        for step in range(args.every, args.steps + 1, args.every):
            cql.fit(dataset, n_steps=args.every, n_steps_per_epoch=args.every, show_progress=False,
                    logger_adapter=d3rlpy.logging.NoopAdapterFactory())
            score = d3rlpy.metrics.evaluate_qlearning_with_environment(cql, env, n_trials=args.episodes)
            returns.setdefault(step, []).append(float(score))
            print(f"seed {seed} step {step}: mean return {score:.1f} over {args.episodes} episodes", flush=True)
    r_random, r_expert = agent["random"]["return_mean"], agent["expert"]["confirm_return"]
    print(f"\nd3rlpy {d3rlpy.__version__} CQL, alpha {args.alpha:g}, on {args.run}/datasets/soa-v0; seeds "
          f"{args.seeds}; normalised: 0 = random ({r_random:.1f}), 100 = the expert ({r_expert:.1f})\n")
    print("| step | mean return (per seed) | normalised (mean over seeds) |\n|---:|---|---:|")
    for step, rs in returns.items():
        norm = 100 * (statistics.mean(rs) - r_random) / (r_expert - r_random)
        print(f"| {step:,} | {', '.join(f'{r:.0f}' for r in rs)} | {norm:.1f} |")


if __name__ == "__main__":
    main()
