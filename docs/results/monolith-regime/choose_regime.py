"""Apply the regime rule of ``recipes/monolith-regime.toml`` to a finished run of it (prints a Markdown table).

    python docs/results/monolith-regime/choose_regime.py runs/monolith-regime

Scores are each run's held-out final evaluation (``RUN/eval/<run>.json``, 100 episodes on starts no
training run saw), aggregated as the IQM over seeds with a 95% stratified-bootstrap interval
(``uges_cli.report.stats``). The rule, as the recipe states it: the regime with the highest
soa-only IQM; of those within 0.05 of it, the largest alpha, then the smaller lr, then the longer
target period; it must reach behaviour cloning of D_SOA and the success of the policy that made
D_SOA.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

from uges_cli.report import stats

TOLERANCE = 0.05


def main(run: Path) -> None:
    scores: dict[str, list[float]] = {}
    for f in sorted((run / "eval").glob("*.json")):
        r = json.loads(f.read_text())
        label = re.sub(r"^mix-s\d+-|-s\d+$", "", r["train_run"].split("/")[-1])
        scores.setdefault(label, []).append(float(r["success_rate"]))
    est = {k: stats.aggregate(np.array(v), reps=2000, seed=0) for k, v in scores.items()}
    mix = json.loads(next((run / "datasets").glob("mix-s0-v0/data/metadata.json")).read_text())
    pool = mix["uges"]["composition"]["sources"]["soa"]
    behaviour = pool["available_successful"] / pool["available_episodes"]

    def key(label: str) -> tuple[float, float, float]:
        m = re.search(r"alpha([\d.e-]+)-lr([\d.e-]+)-target-update(\d+)", label)
        return float(m.group(1)), float(m.group(2)), float(m.group(3))

    cql = {k: e for k, e in est.items() if k.startswith("soa-only")}
    best = max(e.point for e in cql.values())
    near = [k for k, e in cql.items() if e.point >= best - TOLERANCE]
    chosen = sorted(near, key=lambda k: (-key(k)[0], key(k)[1], -key(k)[2]))[0]
    bc = max((e.point, k) for k, e in est.items() if k.startswith("bc-"))
    print("| run group | seeds | held-out success, IQM [95% CI] |")
    print("|---|---:|---|")
    for k in sorted(est, key=lambda k: (not k.startswith("bc"), k)):
        e = est[k]
        mark = " **(chosen)**" if k == chosen else ""
        print(f"| {k}{mark} | {len(scores[k])} | {e.point:.3f} [{e.lo:.3f}, {e.hi:.3f}] |")
    print(f"\nbehaviour policy of D_SOA (its pool's success over {pool['available_episodes']} episodes): "
          f"{behaviour:.3f}")
    print(f"best soa-only IQM {best:.3f}; within {TOLERANCE}: {', '.join(sorted(near))}")
    c = cql[chosen]
    print(f"chosen: {chosen}: {c.point:.3f} [{c.lo:.3f}, {c.hi:.3f}]; best BC ({bc[1]}) {bc[0]:.3f}; "
          f"reaches BC: {c.point >= bc[0]}; reaches the behaviour policy: {c.point >= behaviour}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
