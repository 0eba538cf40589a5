"""``uges demo`` serial, with ``--jobs 2`` and on a local Ray instance, side by side (run by hand, not in CI).

    python bench/bench_executor.py [--jobs 2] [--grid] [--set train.steps=500] [--keep DIR]
                                   [--modes serial jobs ray] [--repeat N]

1. ``uges demo --jobs 1``, ``--jobs N`` and ``--executor ray --jobs N``, each
   from nothing: the whole command, as a user runs it (the datasets are tasks
   of the same graph as the cells, so with N jobs the two collections run side
   by side, the mixes N at a time, and cells start as soon as their mix is
   there). The serial run's step lines also give its datasets' time.
2. With ``--grid``, also ``--jobs N`` and ray on copies of the serial run's
   datasets (collect and mix skipped): the cells alone, against the serial
   run's whole time less its datasets.
3. Ray's start-up cost: start + stop of the same local
   instance, alone, and what the ray run itself recorded in its manifest
   (how long its instance took to start).

``--modes`` picks the modes (the first one is the reference the others are
compared with: serial by default); ``--repeat N`` runs them N times in turn
and compares medians. Each run's cells' own training time (the sum of their
step lines) is printed too: it is the same work in every mode, so where it
differs between runs, the machine's load changed under them.

Prints wall times, the speed-ups over serial, and whether the runs'
evaluations and final checkpoints are identical (they must be). Each run is a
fresh ``uges`` process, as a user starts it. The speed-up is bounded by the
cores actually free: on a machine shared with other work, say so with the
figures.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def uges(args: list[str], log: Path) -> float:
    """Run ``uges ARGS`` (stderr to ``log``) and return its wall time."""
    t0 = time.perf_counter()
    with open(log, "w") as err:
        proc = subprocess.run([sys.executable, "-m", "uges_cli.cli", *args], stdout=subprocess.PIPE, stderr=err,
                              text=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"uges {' '.join(args)} failed (exit {proc.returncode}); see {log}")
    return wall


def dataset_seconds(log: Path) -> float:
    """The collect and mix steps' own times, from the step lines."""
    return sum(float(m.group(1)) for m in re.finditer(r"\] (?:collect|mix) .*: done in ([0-9.]+)s", log.read_text()))


def train_seconds(log: Path) -> float:
    """The cells' training steps' own times, from the step lines: the same work in every mode, so a
    difference between modes says how much the machine's load (not the executor) changed."""
    return sum(float(m.group(1)) for m in re.finditer(r"\] train .*: done in ([0-9.]+)s", log.read_text()))


def datasets_only(src: Path, dest: Path) -> None:
    shutil.copytree(src, dest)
    for sub in ("train", "eval", "report"):
        shutil.rmtree(dest / sub, ignore_errors=True)


def ray_startup(cpus: int) -> float:
    """Seconds to start and stop a local instance as ``uges run --executor ray`` does (imports excluded)."""
    code = ("import time, ray; from uges_cli.run.executors.ray_tasks import OBJECT_STORE_BYTES, QUIET; "
            f"t = time.perf_counter(); ray.init(num_cpus={cpus}, object_store_memory=OBJECT_STORE_BYTES, **QUIET); "
            "ray.shutdown(); print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    return float(out.stdout.strip().splitlines()[-1])


def executor_record(run: Path) -> str:
    """How the run's manifest describes its executor (the ray run: its start-up)."""
    entries = json.loads((run / "manifest.json").read_text()).get("entries", [])
    return next((e.get("executor", "?") for e in reversed(entries) if e.get("command") == "run"), "?")


def results(run: Path) -> dict:
    """What must be identical: every evaluation's returns and every final checkpoint's tensors."""
    import torch

    out = {}
    for f in sorted((run / "eval").glob("*.json")):
        d = json.loads(f.read_text())
        out[f.name] = (d.get("returns"), d.get("lengths"))
    for f in sorted((run / "train").glob("*/last.pt")):
        ck = torch.load(f, weights_only=True)
        out[str(f.relative_to(run))] = {k: v.tolist() for k, v in ck["learner"].items() if hasattr(v, "tolist")} \
            if isinstance(ck.get("learner"), dict) else repr(ck.get("learner"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--grid", action="store_true", help="Also time the cells alone, on copies of the datasets.")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="Override a demo value in all runs (e.g. train.steps=500 for a quick look).")
    ap.add_argument("--keep", type=Path, default=None, help="Keep the runs in this folder.")
    ap.add_argument("--repeat", type=int, default=1, help="Run the modes this many times in turn (medians).")
    ap.add_argument("--modes", nargs="+", choices=("serial", "jobs", "ray"), default=["serial", "jobs", "ray"],
                    help="Modes to run, the first one the reference (default: all three, serial first).")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench-executor-"))
    root.mkdir(parents=True, exist_ok=True)
    sets = [a for s in args.sets for a in ("--set", s)]
    jobs = f"jobs{args.jobs}"
    every = {"serial": ["--jobs", "1"], jobs: ["--jobs", str(args.jobs)],
             "ray": ["--executor", "ray", "--jobs", str(args.jobs)]}
    modes = {name: every[name] for name in (jobs if m == "jobs" else m for m in dict.fromkeys(args.modes))}
    first = next(iter(modes))

    whole: dict[str, float] = {}
    cell_s: dict[str, float] = {}
    walls: dict[str, list[float]] = {name: [] for name in modes}
    for rep in range(args.repeat):  # the modes in turn, so that a change of load falls on all of them
        for name, extra in modes.items():
            tag = name if rep == 0 else f"{name}-{rep + 1}"
            run = root / tag
            shutil.rmtree(run, ignore_errors=True)
            walls[name].append(uges(["demo", "--run-dir", str(run), *extra, *sets], root / f"{tag}.log"))
            cell_s[tag] = train_seconds(root / f"{tag}.log")
    whole = {name: statistics.median(w) for name, w in walls.items()}
    t_data = dataset_seconds(root / f"{first}.log") if first == "serial" else None
    grid: dict[str, float] = {}
    if args.grid:
        if t_data is None:
            sys.exit("--grid needs the serial run first (its datasets are copied)")
        grid["serial"] = whole["serial"] - t_data
        for name, extra in modes.items():
            if name == "serial":
                continue
            run = root / f"{name}-grid"
            shutil.rmtree(run, ignore_errors=True)
            datasets_only(root / "serial", run)
            grid[name] = uges(["demo", "--run-dir", str(run), *extra, *sets], root / f"{name}-grid.log")
    t_ray = ray_startup(args.jobs) if "ray" in modes else None

    ref = results(root / first)
    runs = [tag for tag in cell_s if tag != first] + [f"{name}-grid" for name in grid if name != "serial"]
    same = {name: results(root / name) == ref for name in runs}
    print(f"uges demo on {os.cpu_count()} cores (load average at the end: "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}), runs in {root}")
    if t_data is not None:
        print(f"  serial datasets (collect + mix, from its step lines): {t_data:6.1f} s")
    many = f" (median of {args.repeat}, in turn)" if args.repeat > 1 else ""
    print(f"  {'mode':<10} {'whole demo s':>13} {'speed-up':>9}  identical   runs' wall s; cells' own train s{many}")
    for name, w in whole.items():
        tags = [name] + [f"{name}-{rep + 1}" for rep in range(1, args.repeat)]
        tag = "(reference)" if name == first else all(same[t] for t in tags)
        each = ", ".join(f"{x:.1f}" for x in walls[name])
        print(f"  {name:<10} {w:13.1f} {whole[first] / w:8.2f}x  {str(tag):<11} {each}; "
              f"{', '.join(f'{cell_s[t]:.0f}' for t in tags)}")
    if "ray" in whole and jobs in whole:
        print(f"  ray vs --jobs {args.jobs}, whole demo: {whole['ray'] / whole[jobs] - 1:+.1%}")
    if args.grid:
        print("  cells alone (datasets copied; serial: whole less its datasets):")
        for name, g in grid.items():
            tag = "(reference)" if name == "serial" else same[f"{name}-grid"]
            print(f"  {name:<10} {g:13.1f} {grid['serial'] / g:8.2f}x  {tag}")
        if "ray" in grid and jobs in grid:
            print(f"  ray vs --jobs {args.jobs}, cells alone: {grid['ray'] / grid[jobs] - 1:+.1%}")
    if t_ray is not None:
        print(f"  ray start-up (start + stop of the {args.jobs}-CPU local instance, alone): {t_ray:.1f} s")
        print(f"  the ray run's own record: {executor_record(root / 'ray')}")
    if not all(same.values()):
        sys.exit("results differ between modes")
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
