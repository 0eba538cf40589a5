"""Apply the regime rule of a regime recipe to a finished run of it (prints a Markdown table).

    python docs/results/choose_regime.py runs/monolith-regime
    python docs/results/choose_regime.py runs/halfcheetah-regime

The rule, as ``recipes/monolith-regime.toml``, ``recipes/halfcheetah-regime.toml`` and
``recipes/ant-regime.toml`` state it: the regime with the highest soa-only score; of those within
the tolerance of it (0.05 of success, 5 points of normalised score), the largest alpha, then the
smaller lr, then the longer target period, then the longer training, then the shorter actor warm
start (whichever of them the sweep varies); it must reach behaviour cloning of D_SOA (at its best
length of training) and the score
of the policy that made D_SOA.

A checkpoint inside an actor warm start (``--actor-bc-steps``; its step at most the warm start's
length) is shown but not a candidate: its actor has only cloned the data so far.

The length of training is a dimension of the regime where a run's checkpoints were evaluated too
(``uges eval RUN/train/NAME/checkpoints/NNNNNNN.pt``, which writes ``RUN/eval/NAME-STEP.json``): a
checkpoint at step k is the final state of a k-step run of the same seed, since nothing these
samplers and learners do depends on the planned length. Run groups are then labelled ``...-stepsK``.

Scores are each run's held-out final evaluation (``RUN/eval/<run>.json``, on starts no training
run saw): held-out success on Monolith, the normalised return (0 = random, 100 = the expert) on the
MuJoCo tasks; aggregated as the IQM over seeds with a 95% stratified-bootstrap interval
(``uges_cli.report.stats``). The behaviour policy's score is that of the SOA pool it collected
(``RUN/datasets/soa-v0``): its success rate, or its mean return normalised the same way.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

from uges_cli.report import stats

#: The tolerance of "within" by metric: a share of success, or points of normalised score.
TOLERANCE = {"success_rate": 0.05, "normalized_score": 5.0}
#: The swept options in tie-break order, with the direction that wins: larger alpha, smaller lr, longer target,
#: longer training, then the shorter actor warm start (more of the run is CQL's own policy step).
TIE_BREAK = (("alpha", -1), ("lr", 1), ("target-update", -1), ("steps", -1), ("actor-bc-steps", 1))


def sweep_values(label: str) -> dict[str, float]:
    """The swept options named in a run group's label, e.g. ``soa-only-alpha0.1-lr0.0003-target-update250``."""
    # actor-bc-steps before steps: the warm start's name ends in "-steps"
    return {k: float(v) for k, v in re.findall(r"-(actor-bc-steps|alpha|lr|target-update|steps)([\d.e-]+?)(?=-|$)",
                                                label)}


def behaviour_score(run: Path, metric: str) -> tuple[float, str]:
    """The score of the policy that made D_SOA, from its collection's metadata, and what it is."""
    meta = json.loads(next((run / "datasets").glob("soa-v*/data/metadata.json")).read_text())
    s = meta["uges"]["stats"]
    if metric == "success_rate":
        return s["successful"] / s["episodes"], f"its pool's success over {s['episodes']} episodes"
    lo, hi = meta["ref_min_score"], meta["ref_max_score"]
    return (100.0 * (s["mean_return"] - lo) / (hi - lo),
            f"its pool's mean return over {s['episodes']} episodes ({s['mean_return']:.1f}), normalised")


def main(run: Path) -> None:
    files = [json.loads(f.read_text()) for f in sorted((run / "eval").glob("*.json"))]
    metric = "success_rate" if files[0].get("normalized_score") is None or "Monolith" in files[0]["env_id"] \
        else "normalized_score"
    by_step: dict[tuple[str, int], list[float]] = {}
    for r in files:
        label = re.sub(r"^mix-s\d+-|-s\d+$", "", r["train_run"].split("/")[-1])
        by_step.setdefault((label, int(r["step"])), []).append(float(r[metric]))
    several = len({step for _, step in by_step}) > 1
    scores = {(f"{label}-steps{step}" if several else label): v for (label, step), v in sorted(by_step.items())}
    est = {k: stats.aggregate(np.array(v), reps=2000, seed=0) for k, v in scores.items()}
    behaviour, means = behaviour_score(run, metric)
    tolerance = TOLERANCE[metric]

    def key(label: str) -> tuple[float, ...]:
        values = sweep_values(label)
        return tuple(sign * values[name] for name, sign in TIE_BREAK if name in values)

    def in_warm_start(label: str) -> bool:  # a checkpoint whose actor has only cloned the data yet: not CQL's
        values = sweep_values(label)
        return values.get("steps", float("inf")) <= values.get("actor-bc-steps", 0)

    cql = {k: e for k, e in est.items() if k.startswith("soa-only") and not in_warm_start(k)}
    best = max(e.point for e in cql.values())
    near = [k for k, e in cql.items() if e.point >= best - tolerance]
    chosen = sorted(near, key=key)[0]
    bc = max((e.point, k) for k, e in est.items() if k.startswith("bc-"))
    what = "held-out success" if metric == "success_rate" else "held-out normalised score"
    print(f"| run group | seeds | {what}, IQM [95% CI] |")
    print("|---|---:|---|")
    for k in sorted(est, key=lambda k: (not k.startswith("bc"), k)):
        e = est[k]
        mark = " **(chosen)**" if k == chosen else ""
        print(f"| {k}{mark} | {len(scores[k])} | {e.point:.3f} [{e.lo:.3f}, {e.hi:.3f}] |")
    print(f"\nbehaviour policy of D_SOA ({means}): {behaviour:.3f}")
    print(f"best soa-only IQM {best:.3f}; within {tolerance:g}: {', '.join(sorted(near))}")
    c = cql[chosen]
    print(f"chosen: {chosen}: {c.point:.3f} [{c.lo:.3f}, {c.hi:.3f}]; best BC ({bc[1]}) {bc[0]:.3f}; "
          f"reaches BC: {c.point >= bc[0]}; reaches the behaviour policy: {c.point >= behaviour}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
