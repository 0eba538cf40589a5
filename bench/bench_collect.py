"""Collection overhead against bare env stepping (run by hand, not in CI).

    python bench/bench_collect.py [--steps 20000] [--obs state]

Measures, side by side in one process, with the same random-action policy:
  bare      env.reset/env.step in a plain loop
  rollout   uges's episode loop (preallocated buffers, success rule), no writing
  collect   rollout + streaming the episodes into a Minari dataset on disk
and prints steps/s and each one's overhead over bare stepping.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import uges_cli  # noqa: F401
from uges_cli.data.minari_write import write_dataset
from uges_cli.envs.make import make_env
from uges_cli.rollout.core import SuccessRule, collect_episodes, episode_seed
from uges_cli.rollout.policies import RandomPolicy


def bare(env, steps: int) -> float:
    policy = RandomPolicy(env)
    t0 = time.perf_counter()
    n = i = 0
    while n < steps:
        policy.reset(episode_seed(0, i))
        env.reset(seed=episode_seed(0, i))
        i += 1
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(policy(None))
            done = term or trunc
            n += 1
    return n / (time.perf_counter() - t0)


def episodes_for(env, steps: int):
    counter = {"n": 0}

    def gen():
        for ep in collect_episodes(env, RandomPolicy(env), seed=0, source="random", success_rule=SuccessRule(),
                                   episodes=10**9):
            yield ep
            counter["n"] += ep.length
            if counter["n"] >= steps:
                return

    return gen(), counter


def rollout(env, steps: int) -> float:
    gen, counter = episodes_for(env, steps)
    t0 = time.perf_counter()
    for _ in gen:
        pass
    return counter["n"] / (time.perf_counter() - t0)


def collect(env, steps: int) -> float:
    gen, counter = episodes_for(env, steps)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        write_dataset(Path(d) / "bench-v0", gen, observation_space=env.observation_space,
                      action_space=env.action_space, env_spec=env.spec, algorithm_name="random",
                      description="bench")
        return counter["n"] / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--obs", default="state")
    p.add_argument("--env", default="uges/Monolith-v0")
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    opts = {"obs": a.obs} if a.env == "uges/Monolith-v0" else {}
    env = make_env(a.env, **opts)
    rows = {"bare": [], "rollout": [], "collect": []}
    for _ in range(a.repeats):  # interleaved so that machine noise hits all three alike
        rows["bare"].append(bare(env, a.steps))
        rows["rollout"].append(rollout(env, a.steps))
        rows["collect"].append(collect(env, a.steps))
    env.close()
    base = float(np.median(rows["bare"]))
    print(f"{a.env} obs={a.obs} steps={a.steps} repeats={a.repeats} (median)")
    for k, v in rows.items():
        m = float(np.median(v))
        print(f"  {k:8s} {m:10,.0f} steps/s   overhead vs bare {100 * (base / m - 1):6.1f}%")


if __name__ == "__main__":
    main()
