"""What UGES's probe costs per training step: UGES against naive on the same data, side by side (by hand, not CI).

    python bench/bench_probe.py [--obs depth] [--steps 300] [--repeat 3] [--threads 1]
                                [--critics 10] [--quantiles 200] [--hidden 256] [--keep DIR]
                                [--baseline CHECKOUT]

Makes a Monolith mix once (``uges run recipes/monolith-depth.toml`` with its cells
cut to one step; ``--obs state`` for the state task), then trains ``uges train
--sampler naive`` and ``--sampler uges`` on it in turn, ``--repeat`` times, each for
``--steps`` steps at ``--threads`` torch threads (recipes run cells at 1), with no
evaluation but the final one. With ``--baseline``, the same two runs of another
checkout's ``uges_cli`` (``PYTHONPATH``) follow in every repeat. Reported: each
sampler's training speed (the median of its ``metrics.jsonl`` lines' ``steps_per_s``,
which exclude evaluations and checkpoints) and UGES's cost per step against naive,
repeat by repeat, and the median of those paired costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def uges(args: list[str], log: Path, code: Path | None = None) -> None:
    env = {**os.environ, "PYTHONPATH": str(code)} if code is not None else None
    with open(log, "w") as out:
        proc = subprocess.run([sys.executable, "-m", "uges_cli.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                              env=env)
    if proc.returncode != 0:
        sys.exit(f"uges {' '.join(args)} failed (exit {proc.returncode}); see {log}")


def steps_per_s(train_dir: Path) -> float:
    """The median training speed of a run's metrics lines (its first line, with the warm-up, left out)."""
    lines = [json.loads(x) for x in (train_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    rates = [r["steps_per_s"] for r in lines if r.get("kind") == "train"][1:]
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--obs", default="depth", choices=["depth", "state"])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--critics", type=int, default=10)
    ap.add_argument("--quantiles", type=int, default=200)
    ap.add_argument("--hidden", default="256")
    ap.add_argument("--keep", type=Path, help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--baseline", type=Path, help="another checkout whose uges_cli runs the same cells too")
    args = ap.parse_args()

    root = args.keep or Path(tempfile.mkdtemp(prefix="uges-bench-probe-"))
    root.mkdir(parents=True, exist_ok=True)
    recipe = HERE.parent / "recipes" / ("monolith-depth.toml" if args.obs == "depth" else "monolith-state.toml")
    run = root / "run"
    if not (run / "datasets").is_dir():
        t0 = time.perf_counter()
        uges(["run", str(recipe), "--run-dir", str(run), "--set", "mix.expert_trajectories=[10]",
              "--set", "train.seeds=[0]", "--set", 'train.samplers=["naive"]', "--set", "train.steps=1",
              "--set", "train.eval_episodes=1", "--set", "eval.episodes=1"], root / "datasets.log")
        print(f"datasets made in {time.perf_counter() - t0:.0f} s (once; not timed below)")
    shutil.rmtree(run / "train", ignore_errors=True)
    mix = next(p.name for p in (run / "datasets").iterdir() if p.name.startswith("mix"))

    codes = {"this checkout": None, **({f"baseline {args.baseline}": args.baseline} if args.baseline else {})}
    costs: dict[str, list[float]] = {c: [] for c in codes}
    for rep in range(args.repeat):
        for label, code in codes.items():
            rate = {}
            for sampler in ("naive", "uges"):
                name = f"{sampler}-{len(costs[label])}-{'b' if code else 'c'}"
                uges(["train", "--dataset", mix, "--sampler", sampler, "--steps", str(args.steps),
                      "--run-dir", str(run), "--name", name, "--threads", str(args.threads),
                      "--critics", str(args.critics), "--quantiles", str(args.quantiles), "--hidden", args.hidden,
                      "--batch-size", "32", "--eval-every", "0", "--eval-episodes", "1",
                      "--checkpoint-every", str(args.steps), "--log-every", str(max(1, args.steps // 6))],
                     root / f"{name}.log", code)
                rate[sampler] = steps_per_s(run / "train" / name)
            costs[label].append(rate["naive"] / rate["uges"] - 1)
            print(f"  repeat {rep + 1}, {label}: naive {rate['naive']:.2f} steps/s, uges {rate['uges']:.2f} "
                  f"steps/s, UGES costs {100 * costs[label][-1]:+.1f}% per step", flush=True)

    print(f"\n{args.obs} Monolith, M = {args.critics}, {args.quantiles} quantiles, hidden {args.hidden}, batch 32, "
          f"--threads {args.threads}, {args.steps} steps x {args.repeat} repeats; {os.cpu_count()} CPUs "
          f"({platform.processor() or platform.machine()}), load average at the end {os.getloadavg()[0]:.1f}")
    for label, c in costs.items():
        print(f"{label}: UGES's probe costs {100 * statistics.median(c):+.1f}% per step (median of the repeats' "
              f"paired costs; {', '.join(f'{100 * x:+.1f}%' for x in c)})")
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
