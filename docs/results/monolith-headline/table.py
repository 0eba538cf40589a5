"""The README's headline table from a finished ``uges run recipes/monolith-headline.toml`` (prints Markdown).

    python docs/results/monolith-headline/table.py runs/monolith-headline

One row per sampler, one column per amount of human data: the held-out final success (each run's
``RUN/eval/<run>.json``, 100 episodes on starts no training run saw) as the IQM over seeds with its
95% stratified-bootstrap interval (``uges_cli.report.stats``, 2,000 resamples, seed 0), and the
expert share of the batches (mean over seeds of each run's share, from its ``metrics.jsonl``).
The paired comparisons and their tests are in the run's own report (``RUN/report/summary.md``).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

from uges_cli.report import stats

ORDER = ["uges", "uges-calibrated", "naive", "ratio", "ratio-x0.05", "ratio-x0.1", "ratio-x0.2", "ratio-x0.3",
         "ratio-x0.5", "shuffled", "schedule", "return-weighted", "failures-removed", "uncertainty-weighted",
         "bc-naive", "expert-only", "soa-only"]


def expert_share(train_dir: Path) -> float:
    lines = [json.loads(x) for x in (train_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    shares, last, total = 0.0, 0, 0
    for r in lines:
        if r.get("kind") == "train":
            shares += r["expert_share"] * (r["step"] - last)
            total += r["step"] - last
            last = r["step"]
    return shares / total


def main(run: Path) -> None:
    cells: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for f in sorted((run / "eval").glob("*.json")):
        r = json.loads(f.read_text())
        name = Path(r["train_run"]).name
        m = re.match(r"mix-s\d+-e(\d+)-(.+)-s\d+$", name)
        amount, label = int(m.group(1)), m.group(2)
        cells.setdefault((label, amount), []).append((float(r["success_rate"]), expert_share(run / "train" / name)))
    amounts = sorted({a for _, a in cells})
    labels = [s for s in ORDER if any((s, a) in cells for a in amounts)]
    labels += sorted({s for s, _ in cells} - set(labels))
    print("| sampler | " + " | ".join(f"{a} human: success [95% CI], share" for a in amounts) + " |")
    print("|---|" + "---|" * len(amounts))
    for s in labels:
        row = []
        for a in amounts:
            vals = cells.get((s, a))
            if not vals:
                row.append("-")
                continue
            e = stats.aggregate(np.array([v for v, _ in vals]), reps=2000, seed=0)
            row.append(f"{e.point:.2f} [{e.lo:.2f}, {e.hi:.2f}], {np.mean([x for _, x in vals]):.2f} (n={len(vals)})")
        print(f"| {s} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
