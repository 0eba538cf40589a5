"""Loading a paper-scale dataset: peak memory and time of ``ReplayData.from_dataset`` (run by hand).

    python bench/bench_memory.py [--obs state depth] [--scale 1.0] [--keep DIR]

Writes, with uges's own writer, a synthetic dataset of the paper's Monolith
scale: 10,000 successful SOA trajectories (45 steps each, the paper's 13,500
steps per 300) plus 2,500 expert ones (25 steps, 5,000 per 200), as state
vectors (7 float32) or 48x48 depth images (1x48x48 uint8); ``--scale`` shrinks
both counts. Then, each in a fresh subprocess so that peaks do not mix:

  old   the loader before this change (a copy below: every episode read through
        Minari into a list, then flattened into new arrays)
  new   today's ``ReplayData.from_dataset`` (arrays allocated once, each episode
        read from the HDF5 file into its slice)

and prints each one's load time, its peak RSS above the RSS just before loading
(``resource.getrusage`` ru_maxrss against /proc/self/status VmRSS), and that
peak as a multiple of the loaded arrays' size.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import numpy as np
import torch  # imported before measuring: its own memory is not the dataset's
from uges_cli.data.replay import ReplayData, check_finite, split_roles
from uges_cli.data.minari_ids import minari_modules
from uges_cli.data.minari_read import open_dataset
minari_modules()  # minari and h5py imported before measuring, for the same reason
from uges_cli.data.transitions import flatten

def rss_kb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])

def old_load(path):
    reader = open_dataset(path)
    episodes = list(reader.iter_episodes())
    check_finite(episodes, Path(path).name)
    t = flatten(episodes)
    roles = split_roles([e.extra.get("role") for e in episodes], [e.source for e in episodes], t.episode)
    out = ReplayData(t, roles)
    out.reader = reader
    return out

which, path = sys.argv[1], sys.argv[2]
base = rss_kb()
t0 = time.perf_counter()
data = old_load(path) if which == "old" else ReplayData.from_dataset(Path(path))
secs = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
arrays = sum(x.numel() * x.element_size() for x in (data.observations, data.obs_index, data.actions,
                                                   data.rewards, data.terminated))
arrays += sum(a.nbytes for a in (data.transitions.truncated, data.transitions.episode, data.transitions.source))
print(json.dumps({"which": which, "seconds": secs, "peak_above_start_mb": (peak - base) / 1024,
                  "arrays_mb": arrays / 2**20, "transitions": data.n}))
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


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--obs", nargs="+", default=["state", "depth"], choices=["state", "depth"])
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--keep", type=Path, default=None, help="write (or reuse) the datasets here")
    p.add_argument("--loaders", nargs="+", default=["old", "new"], choices=["old", "new"])
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for obs in a.obs:
            path = root / f"paper-{obs}-v0"
            if not path.exists():
                path = write(root, obs, a.scale)
            print(f"\n{obs}: {path}", flush=True)
            for which in a.loaders:
                out = subprocess.run([sys.executable, "-c", CHILD, which, str(path)], capture_output=True,
                                     text=True, check=True).stdout
                r = json.loads(out.strip().splitlines()[-1])
                print(f"  {which}: {r['transitions']} transitions, arrays {r['arrays_mb']:.0f} MB, load "
                      f"{r['seconds']:.1f} s, peak RSS above start {r['peak_above_start_mb']:.0f} MB = "
                      f"{r['peak_above_start_mb'] / r['arrays_mb']:.2f}x the arrays", flush=True)


if __name__ == "__main__":
    main()
