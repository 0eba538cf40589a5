"""Fused cells against cells alone: a grid of the headline's cell shape, side by side (run by hand, not in CI).

    python bench/bench_fused.py [--fuse 1 4 10] [--jobs 2] [--seeds 10] [--repeat 2] [--keep DIR]
                                [--recipe recipes/monolith-headline.toml] [--set KEY=VALUE ...]

The grid is the headline recipe's cell shape (M = 5 QR-DQN critics, 32 quantiles,
hidden [128, 128], batch 32, 2,000 steps, evaluations of 10 episodes every 250
steps, a final evaluation of 100 episodes) with 2 samplers (UGES and naive) x
``--seeds`` seeds on one amount of human data (10 trajectories): 20 cells by
default. Its datasets are made once (``uges run`` on the recipe, its cells
dropped), then each ``--fuse`` value runs the same cells with ``--jobs`` workers
on a copy of them, as a user would (``uges run ... --fuse N``), in turn, ``--repeat``
times. Reported: wall time of the cells (datasets excluded), cells per hour, the
ratio to the first ``--fuse`` value (the reference; 1 = today's cells alone), the
spread over repeats, and whether every run's evaluations and checkpoints are the
same bit for bit as the reference's (they must be: ``tests/run_compare.py``).
"""

from __future__ import annotations

import argparse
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
sys.path.insert(0, str(HERE.parent / "tests"))

from run_compare import differences  # noqa: E402


def uges(args: list[str], log: Path) -> float:
    """Run ``uges ARGS`` (its output to ``log``) and return its wall time."""
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.run([sys.executable, "-m", "uges_cli.cli", *args], stdout=out, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"uges {' '.join(args)} failed (exit {proc.returncode}); see {log}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recipe", default=str(HERE.parent / "recipes" / "monolith-headline.toml"))
    ap.add_argument("--fuse", type=int, nargs="+", default=[1, 10], help="group sizes; the first is the reference")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--samplers", nargs="+", default=["uges", "naive"])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="more recipe overrides")
    ap.add_argument("--keep", type=Path, help="keep the runs here (default: a temporary folder)")
    args = ap.parse_args()

    root = args.keep or Path(tempfile.mkdtemp(prefix="uges-bench-fused-"))
    root.mkdir(parents=True, exist_ok=True)
    samplers = "[" + ",".join(f'"{s}"' for s in args.samplers) + "]"
    seeds = "[" + ",".join(str(s) for s in range(args.seeds)) + "]"
    sets = ["--set", f"train.samplers={samplers}", "--set", f"train.seeds={seeds}",
            "--set", "mix.expert_trajectories=[10]"]
    for s in args.sets:
        sets += ["--set", s]
    cells = len(args.samplers) * args.seeds

    data = root / "datasets-run"
    if not (data / "datasets").is_dir():
        t = uges(["run", args.recipe, "--run-dir", str(data), "--jobs", str(args.jobs), *sets,
                  "--set", "train.seeds=[0]", "--set", 'train.samplers=["naive"]', "--set", "train.steps=1",
                  "--set", "eval.episodes=1"], root / "datasets.log")
        print(f"datasets made in {t:.0f} s (once; not timed below)")

    walls: dict[int, list[float]] = {f: [] for f in args.fuse}
    runs: dict[int, Path] = {}
    for rep in range(args.repeat):
        for fuse in args.fuse:
            run = root / f"fuse{fuse}-r{rep}"
            shutil.rmtree(run, ignore_errors=True)
            shutil.copytree(data, run)
            for sub in ("train", "eval", "report"):
                shutil.rmtree(run / sub, ignore_errors=True)
            w = uges(["run", args.recipe, "--run-dir", str(run), "--jobs", str(args.jobs), "--fuse", str(fuse), *sets],
                     root / f"fuse{fuse}-r{rep}.log")
            walls[fuse].append(w)
            runs.setdefault(fuse, run)
            print(f"  repeat {rep + 1}: --fuse {fuse:<3} {w:7.1f} s", flush=True)

    ref = args.fuse[0]
    print(f"\n{cells} cells ({' x '.join(args.samplers)} x {args.seeds} seeds), --jobs {args.jobs}, "
          f"--threads 1; {os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), "
          f"load average at the end {os.getloadavg()[0]:.1f}")
    print(f"{'--fuse':<8}{'median s':>10}{'range s':>18}{'cells/hour':>12}{'vs --fuse ' + str(ref):>14}  same files")
    for fuse in args.fuse:
        med = statistics.median(walls[fuse])
        same = "reference" if fuse == ref else ("identical" if not differences(runs[ref], runs[fuse], drop_rates=True)
                                                else "DIFFERENT")
        print(f"{fuse:<8}{med:>10.1f}{f'{min(walls[fuse]):.1f}-{max(walls[fuse]):.1f}':>18}{cells * 3600 / med:>12.0f}"
              f"{statistics.median(walls[ref]) / med:>13.2f}x  {same}")
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
