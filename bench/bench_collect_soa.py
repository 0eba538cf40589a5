"""Collection speed with the sub-optimal agent (SOA) against bare env stepping (run by hand).

    python bench/bench_collect_soa.py [--agent RUN/agents/soa] [--obs state] [--steps 20000]

Without --agent, trains one first with the default settings (Monolith state:
a few seconds to a minute). Measures, interleaved, in one process:

  bare          env.reset/env.step with random actions, one env (bench_collect.py's baseline)
  soa 1 env     uges's episode loop with the SOA policy: one forward pass per step
  soa lockstep  the SOA over K envs side by side (collect --policy soa): one batched forward per step
  + write       lockstep + streaming the episodes into a Minari dataset (what collect does)

and, separately, the SOA forward pass alone: one observation, and a batch of K
(per observation), through ``learner.act`` and as the policy runs it (for
states, with the quantile mean folded into the last layer). Torch runs with one
thread, as collect sets it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_collect import bare  # noqa: E402  (same folder: run as python bench/bench_collect_soa.py)

import uges_cli  # noqa: F401
from uges_cli.agents.qrdqn_agent import load_agent
from uges_cli.agents.qrdqn_online import SOAConfig, train_soa
from uges_cli.data.minari_write import write_dataset
from uges_cli.envs.make import make_env
from uges_cli.rollout.core import SuccessRule, collect_episodes
from uges_cli.rollout.policies import make_policy


def _take(gen, steps: int):
    n = 0
    for ep in gen:
        yield ep
        n += ep.length
        if n >= steps:
            return


def _rate(gen_factory, steps: int, write: bool = False, env=None) -> float:
    counter = {"n": 0}

    def counted():
        for ep in _take(gen_factory(), steps):
            counter["n"] += ep.length
            yield ep

    t0 = time.perf_counter()
    if write:
        with tempfile.TemporaryDirectory() as d:
            write_dataset(Path(d) / "bench-v0", counted(), observation_space=env.observation_space,
                          action_space=env.action_space, env_spec=env.spec, algorithm_name="soa",
                          description="bench")
            return counter["n"] / (time.perf_counter() - t0)
    for _ in counted():
        pass
    return counter["n"] / (time.perf_counter() - t0)


def forward_us(fn, obs_shape, dtype, k: int) -> tuple[float, float]:
    """Microseconds of a greedy forward ``fn(obs [k, ...])``: one observation; a batch of k, per observation."""
    out = []
    for x, reps in ((np.zeros((1, *obs_shape), dtype), 2000), (np.zeros((k, *obs_shape), dtype), 300)):
        with torch.inference_mode():
            for _ in range(20):
                fn(x)
            t0 = time.perf_counter()
            for _ in range(reps):
                fn(x)
        out.append((time.perf_counter() - t0) / reps / len(x) * 1e6)
    return out[0], out[1]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--agent", help="a trained agent (agent.pt or its folder); default: train one now")
    p.add_argument("--obs", default="state")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--lockstep", type=int, default=16)
    a = p.parse_args()
    torch.set_num_threads(1)
    env_id, opts = "uges/Monolith-v0", {"obs": a.obs}
    tmp = None
    if a.agent is None:
        tmp = tempfile.TemporaryDirectory()
        t0 = time.perf_counter()
        res = train_soa(SOAConfig(env=env_id, env_options=opts), Path(tmp.name) / "soa")
        print(f"trained an SOA: {res.env_steps} env steps, {time.perf_counter() - t0:.1f} s, "
              f"measured success {res.measured_success:.3f}")
        a.agent = res.path
    agent = load_agent(a.agent)
    envs = [make_env(env_id, **opts) for _ in range(a.lockstep)]
    env = envs[0]
    policy = make_policy("soa", env, agent=agent)
    rule = SuccessRule()

    def one_env():
        return collect_episodes(env, policy, seed=0, source="soa", success_rule=rule, episodes=10**9)

    def lockstep():
        return collect_episodes(envs, policy, seed=0, source="soa", success_rule=rule, episodes=10**9)

    rows = {"bare": [], "soa 1 env": [], "soa lockstep": [], "+ write": []}
    for _ in range(a.repeats):  # interleaved so that machine noise hits all alike
        rows["bare"].append(bare(env, a.steps))
        rows["soa 1 env"].append(_rate(one_env, a.steps))
        rows["soa lockstep"].append(_rate(lockstep, a.steps))
        rows["+ write"].append(_rate(lockstep, a.steps, write=True, env=env))
    space = env.observation_space
    full = forward_us(lambda x: agent.learner.act(torch.from_numpy(x)), space.shape, space.dtype, a.lockstep)
    used = forward_us(policy._greedy, space.shape, space.dtype, a.lockstep)
    for e in envs:
        e.close()
    base = float(np.median(rows["bare"]))
    print(f"{env_id} obs={a.obs} steps={a.steps} repeats={a.repeats} lockstep={a.lockstep} (median), torch 1 thread")
    for k, v in rows.items():
        m = float(np.median(v))
        print(f"  {k:13s} {m:10,.0f} steps/s   overhead vs bare {100 * (base / m - 1):6.1f}%")
    print(f"  a bare env step: {1e6 / base:.0f} us")
    print(f"  SOA forward, learner.act: {full[0]:.0f} us for one observation, {full[1]:.1f} us per observation "
          f"in a batch of {a.lockstep}")
    if policy.folded:
        print(f"  SOA forward as collect runs it (quantile mean folded into the last layer): {used[0]:.0f} us "
              f"for one, {used[1]:.1f} us per observation in a batch of {a.lockstep}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
