"""One timing of ``DiscreteCQLLearner.update`` on an image dataset, for ``bench_image_ensemble.py``.

    python bench/image_step_timer.py DATASET CxHxW --threads T --steps S --warmup W
        --critics M --quantiles N --hidden H [H ...] --batch B

Prints one JSON line ``{"wall": steps/s, "cpu": steps/s, "code": uges_cli's path}``. It uses whichever
``uges_cli`` is first on ``sys.path``, so the benchmark runs it once against this
checkout and once against an older commit's ``uges_cli`` (``PYTHONPATH``); the
learner's options that an older version lacks (``precision``) are left out there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

import uges_cli
from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.data.replay import ReplayData


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("dataset")
    p.add_argument("shape")
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--warmup", type=int, required=True)
    p.add_argument("--critics", type=int, required=True)
    p.add_argument("--quantiles", type=int, required=True)
    p.add_argument("--hidden", type=int, nargs="+", required=True)
    p.add_argument("--batch", type=int, required=True)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    shape = tuple(int(x) for x in a.shape.split("x"))
    options = dict(n_critics=a.critics, n_quantiles=a.quantiles, hidden_sizes=tuple(a.hidden), seed=0)
    if "precision" in {f.name for f in dataclasses.fields(DiscreteCQLConfig)}:
        options["precision"] = "auto"  # today's default, spelled out
    learner = DiscreteCQLLearner(shape, 4, DiscreteCQLConfig(**options))
    data = ReplayData.from_dataset(a.dataset)
    rng = np.random.default_rng(1)
    batches = [data.batch(rng.integers(0, data.n, a.batch)) for _ in range(a.warmup + a.steps)]
    for i, batch in enumerate(batches):
        if i == a.warmup:
            t0, c0 = time.perf_counter(), time.process_time()
        learner.update(batch)
    print(json.dumps({"wall": a.steps / (time.perf_counter() - t0),
                      "cpu": a.steps / (time.process_time() - c0), "code": uges_cli.__file__}))


if __name__ == "__main__":
    main()
