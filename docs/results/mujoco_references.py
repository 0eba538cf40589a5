"""The reference policies of a MuJoCo run, side by side (prints a Markdown table).

    python docs/results/mujoco_references.py runs/halfcheetah-regime

Reads the run's SAC agent (``RUN/agents/sac/agent.json``) and its two pools (``RUN/datasets/soa-v0``,
``expert-v0``): the random policy, zero actions (a body that stands or lies still), the SOA
snapshot and the expert (their deterministic policies on fresh confirmation episodes), and the two
pools as collected (sampled actions). Scores are normalised as the run's reports normalise them
(0 = random, 100 = the expert's confirmed return) and, for orientation only, with D4RL's reference
scores, which were measured on the v2 envs (other physics versions and, for Ant, other reward terms
than v5's), so they place these agents on the familiar scale and no more.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

#: D4RL's REF_MIN_SCORE / REF_MAX_SCORE (random and expert policies, the v2 envs), by Gymnasium env family.
D4RL_REFERENCE = {"HalfCheetah": (-280.178953, 12135.0), "Ant": (-325.6, 3879.7), "Hopper": (-20.272305, 3234.3),
                  "Walker2d": (1.629008, 4592.3)}


def main(run: Path) -> None:
    agent = json.loads((run / "agents" / "sac" / "agent.json").read_text())
    env = agent["env_id"]
    r_random = agent["random"]["return_mean"]
    expert = agent["expert"]
    soa = next((s["chosen"] for s in agent["selections"] if s.get("role", "soa") == "soa" and "band" in s), None)
    pools = {}
    for name in ("soa", "expert"):
        meta = json.loads((run / "datasets" / f"{name}-v0" / "data" / "metadata.json").read_text())
        pools[name] = meta["uges"]["stats"]
    rows = [("random actions", r_random, f"{agent['random']['episodes']} episodes")]
    if "still" in agent:
        rows.append(("zero actions (still)", agent["still"]["return_mean"], f"{agent['still']['episodes']} episodes"))
    if soa is not None:
        rows.append((f"SOA snapshot, step {soa['step']:,} (deterministic)", soa["confirm_return"],
                     "its confirmation episodes"))
    rows.append(("D_SOA pool (sampled actions)", pools["soa"]["mean_return"], f"{pools['soa']['episodes']} episodes"))
    rows.append((f"expert, step {expert['step']:,} (deterministic)", expert["confirm_return"],
                 f"{expert['confirm_episodes']} episodes"))
    rows.append(("D_H pool (sampled actions)", pools["expert"]["mean_return"], f"{pools['expert']['episodes']} episodes"))
    d4rl = next((v for k, v in D4RL_REFERENCE.items() if env.startswith(k)), None)
    span = expert["confirm_return"] - r_random
    print(f"{env}, SAC seed {agent['seed']}, {agent['agent_steps']:,} env steps")
    print()
    print("| policy | mean return | over | normalised (random 0, expert 100) | D4RL-normalised (orientation) |")
    print("|---|---:|---|---:|---:|")
    for what, ret, over in rows:
        d = "" if d4rl is None else f"{100 * (ret - d4rl[0]) / (d4rl[1] - d4rl[0]):.1f}"
        print(f"| {what} | {ret:,.1f} | {over} | {100 * (ret - r_random) / span:.1f} | {d} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
