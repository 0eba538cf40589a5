"""Loading a paper-scale dataset for training: time and peak memory of ``ReplayData.from_dataset``,
before and after, side by side (run by hand).

    python bench/bench_memory.py [--obs state depth] [--scale 1.0] [--keep DIR] [--dataset DIR ...]
                                 [--reference fc4fcb6] [--repeat 1]

Writes, with uges's own writer, a synthetic dataset of the paper's Monolith
scale: 10,000 successful SOA trajectories (45 steps each, the paper's 13,500
steps per 300) plus 2,500 expert ones (25 steps, 5,000 per 200), as state
vectors (7 float32) or 48x48 depth images (1x48x48 uint8); ``--scale`` shrinks
both counts, ``--dataset`` adds datasets that exist (e.g. a paper-scale run's mix).
Then loads each, every load in a fresh subprocess so that peaks do not mix:

  before  ``ReplayData.from_dataset`` of the ``--reference`` commit (its ``uges_cli``
          extracted with ``git archive``): the loader as it was
  after   today's ``ReplayData.from_dataset`` (this working tree)

and prints each one's load time (wall and CPU), its peak RSS above the RSS just
before loading (``resource.getrusage`` ru_maxrss against /proc/self/status VmRSS;
torch, h5py and minari are imported before), that peak as a multiple of the loaded
arrays' size, and a hash of the loaded arrays, which must be the same on both sides.
The depth dataset is written by today's writer (one HDF5 chunk per episode array);
pass a dataset written before (h5py's guessed chunks, 16 per 48x48 episode) with
``--dataset`` to see what loading existing data gains.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import hashlib, json, resource, sys, time
from pathlib import Path
import numpy as np
import torch  # imported before measuring: its own memory is not the dataset's
torch.set_num_threads(1)
from uges_cli.data.replay import ReplayData
from uges_cli.data.minari_ids import minari_modules
minari_modules()  # minari and h5py imported before measuring, for the same reason

def rss_kb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])

path = sys.argv[1]
base = rss_kb()
t0, c0 = time.perf_counter(), time.process_time()
data = ReplayData.from_dataset(Path(path))
secs, cpu = time.perf_counter() - t0, time.process_time() - c0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
t = data.transitions
kept = [data.observations, data.obs_index, data.actions, data.rewards, data.terminated]
arrays = sum(x.numel() * x.element_size() for x in kept)
arrays += sum(a.nbytes for a in (t.truncated, t.episode, t.source))
h = hashlib.sha256()
for a in [x.numpy() for x in kept] + [t.truncated, t.episode, t.source, data.roles.soa, data.roles.expert]:
    h.update(f"{a.dtype.str}{a.shape}".encode()); h.update(np.ascontiguousarray(a).tobytes())
print(json.dumps({"seconds": secs, "cpu_seconds": cpu, "peak_above_start_mb": (peak - base) / 1024, "arrays_mb": arrays / 2**20,
                  "transitions": data.n, "episodes": int(t.episode[-1]) + 1, "hash": h.hexdigest()[:16],
                  "obs_dtype": str(data.observations.dtype), "module": __import__("uges_cli").__file__}))
"""


def write(root: Path, obs: str, scale: float) -> Path:
    from uges_cli.data.episodes import Episode
    from uges_cli.data.minari_write import write_dataset

    rng = np.random.default_rng(0)
    shape, space = ((7,), gym.spaces.Box(-np.inf, np.inf, (7,), np.float32)) if obs == "state" else \
        ((1, 48, 48), gym.spaces.Box(0, 255, (1, 48, 48), np.uint8))

    def episodes():
        for role, count, length in (("soa", int(10_000 * scale), 45), ("expert", int(2_500 * scale), 25)):
            for _ in range(count):
                o = (rng.standard_normal((length + 1, *shape), dtype=np.float32) if obs == "state"
                     else rng.integers(0, 256, (length + 1, *shape), dtype=np.uint8))
                term = np.zeros(length, bool)
                term[-1] = True
                yield Episode(observations=o, actions=rng.integers(0, 4, length).astype(np.int64),
                              rewards=term.astype(np.float32), terminations=term,
                              truncations=np.zeros(length, bool), source="soa" if role == "soa" else "scripted",
                              success=True, extra={"role": role})

    dest = root / f"paper-{obs}-v0"
    write_dataset(dest, episodes(), observation_space=space, action_space=gym.spaces.Discrete(4), env_spec=None,
                  algorithm_name="synthetic", description="paper-scale synthetic data for bench_memory",
                  author="bench")
    return dest


def reference_tree(commit: str, into: Path) -> Path:
    """``uges_cli`` as it was at ``commit``, extracted under ``into`` (for PYTHONPATH)."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "uges_cli"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def load(path: Path, pythonpath: Path | None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # From a neutral folder, so that ``-c``'s sys.path[0] (the working directory) cannot put
    # this checkout's uges_cli before the reference one.
    out = subprocess.run([sys.executable, "-c", CHILD, str(Path(path).absolute())], capture_output=True,
                         text=True, env=env, cwd=tempfile.gettempdir())
    if out.returncode != 0:
        raise SystemExit(f"loading {path} failed:\n{out.stderr[-2000:]}")
    report = json.loads(out.stdout.strip().splitlines()[-1])
    expected = Path(pythonpath) if pythonpath is not None else REPO
    if not Path(report["module"]).resolve().is_relative_to(expected.resolve()):
        raise SystemExit(f"the child imported {report['module']}, not the uges_cli under {expected}")
    return report


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--obs", nargs="*", default=["state", "depth"], choices=["state", "depth"])
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--keep", type=Path, default=None, help="write (or reuse) the synthetic datasets here")
    p.add_argument("--dataset", type=Path, nargs="*", default=[], help="also load these existing datasets")
    p.add_argument("--reference", default="fc4fcb6", help="the commit whose loader is 'before' ('' for none)")
    p.add_argument("--repeat", type=int, default=1, help="loads per side (the table shows the fastest)")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        sides: list[tuple[str, Path | None]] = [("after", None)]
        if a.reference:
            ref = reference_tree(a.reference, Path(tempfile.mkdtemp(dir=tmp)))
            sides.insert(0, (f"before ({a.reference})", ref))
        paths = []
        for obs in a.obs:
            path = root / f"paper-{obs}-v0"
            if not path.exists():
                print(f"writing {path}...", file=sys.stderr, flush=True)
                write(root, obs, a.scale)
            paths.append(path)
        paths += a.dataset
        print(f"{'dataset':<22} {'side':<18} {'episodes':>8} {'transitions':>11} {'arrays MB':>9} "
              f"{'load s':>7} {'cpu s':>6} {'peak MB':>8} {'peak/arrays':>11}  hash")
        for path in paths:
            results = []
            for name, pythonpath in sides:
                runs = [load(path, pythonpath) for _ in range(a.repeat)]
                r = min(runs, key=lambda x: x["seconds"])
                r["peak_above_start_mb"] = max(x["peak_above_start_mb"] for x in runs)
                results.append(r)
                print(f"{path.name:<22} {name:<18} {r['episodes']:>8} {r['transitions']:>11} {r['arrays_mb']:>9.1f} "
                      f"{r['seconds']:>7.2f} {r['cpu_seconds']:>6.2f} {r['peak_above_start_mb']:>8.0f} "
                      f"{r['peak_above_start_mb'] / r['arrays_mb']:>10.2f}x  {r['hash']}", flush=True)
            if len(results) == 2:
                before, after = results
                same = "same arrays" if before["hash"] == after["hash"] else "ARRAYS DIFFER"
                print(f"{'':<22} {'before / after':<18} {'':>8} {'':>11} {'':>9} "
                      f"{before['seconds'] / after['seconds']:>6.2f}x "
                      f"{before['cpu_seconds'] / after['cpu_seconds']:>5.2f}x "
                      f"{before['peak_above_start_mb'] / max(after['peak_above_start_mb'], 1e-9):>7.2f}x "
                      f"{'':>11}  {same}")
        print("load s: wall time; cpu s: the process's CPU time (what the wall time is on an idle core); "
              "peak: RSS above the RSS just before loading, torch/h5py/minari already imported")


if __name__ == "__main__":
    main()
