"""Image critics: a discrete-CQL learner step at M CNNs, today's code against the old one and d3rlpy.

    python bench/bench_image_ensemble.py [--images 1x48x48 2x100x100] [--critics 10]
        [--quantiles 200] [--hidden 64] [--batch 32] [--steps 20] [--repeats 5] [--threads 2]
        [--no-d3rlpy] [--reference REV | --no-reference]

Side by side in one run, for each image shape (M critics with one CNN each, the
OffWorld authors' CNN, N quantiles, head ``--hidden``, batch B, 4 actions):

  old        the per-member CNN as it was before channels-last and bf16 (a copy of
             it is kept below, ``OldConvEncoder``: M plain conv stacks, float32,
             contiguous NCHW), in today's learner, with the same weights
  fp32       today's ``ConvEncoder`` with ``precision="fp32"`` (on CPU: the loop form)
  auto       today's default, ``precision="auto"``: on CPUs with AVX512-BF16/AMX the
             bf16 ``nets.member_cnn`` form (float32 elsewhere)
  head       the same learner with the CNN replaced by a stub that costs nothing
             (``HeadOnlyEncoder``): the time of the QR-DQN heads, targets, losses and
             Adam alone, so ``auto`` minus ``head`` is what the CNN costs
  then, now  the whole learner step as it was at ``--reference`` (default b4bc50f, the
             code this speed work started from: the commit before the image CNN changed)
             and as it is in this checkout, each timed by ``image_step_timer.py`` in a
             fresh process of its own, the old one reading ``git archive REV uges_cli``
             (``--no-reference`` to skip; needs git and this repository's history)
  d3rlpy     ../shared/tools/d3rlpy-baseline --algo discrete-cql with the same M,
             N and batch (its default pixel encoder, the Nature-DQN CNN, one per
             member), on a synthetic uint8 dataset of that image shape written with
             uges's own writer

Each uges figure is update() on batches indexed from that dataset (uint8 until the
encoder). Runs alternate (old, fp32, auto, d3rlpy, old, ...) so that machine noise
hits all alike; the table shows medians of wall-clock steps/s and, for the uges
variants, of process-CPU-time steps/s (less sensitive to other jobs on the machine),
and the runs' min-max spread.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_write import write_dataset
from uges_cli.data.replay import ReplayData

BASELINE = Path(__file__).resolve().parents[2] / "shared" / "tools" / "d3rlpy-baseline"


class OldConvEncoder(nn.Module):
    """The per-member CNN's forward before this change (its CPU default, ``impl="loop"``),
    reading the weights of a today's ``ConvEncoder`` so both compute from the same numbers."""

    def __init__(self, new):
        super().__init__()
        self.convs = new.convs
        self.n_members = new.n_members
        self.out_dim = new.out_dim

    def forward(self, obs: Tensor) -> Tensor:
        x = obs.float() / 255.0
        b, m = x.shape[0], self.n_members
        weights = [conv.weight.unflatten(0, (m, -1)).unbind(0) for conv in self.convs]
        biases = [conv.bias.unflatten(0, (m, -1)).unbind(0) for conv in self.convs]
        outs = []
        for i in range(m):
            h = x
            for conv, w, bias in zip(self.convs, weights, biases):
                h = torch.relu(F.conv2d(h, w[i], bias[i], stride=conv.stride))
            outs.append(h.reshape(b, -1))
        return torch.stack(outs)


class HeadOnlyEncoder(nn.Module):
    """``[M, B, F]`` features from one elementwise op on the first pixel, with a parameter of
    the CNN's output size: the heads, losses and Adam see a step of normal shape."""

    def __init__(self, new):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(new.n_members, 1, new.out_dim))
        self.n_members = new.n_members
        self.out_dim = new.out_dim

    def forward(self, obs: Tensor) -> Tensor:
        return torch.relu(self.scale * (obs[:, :1, 0, 0].float() / 255.0))


def image_dataset(root: Path, shape: tuple[int, ...], episodes: int = 40, length: int = 100) -> Path:
    """Random uint8 images (the timing does not depend on the pixels), random actions."""
    rng = np.random.default_rng(0)
    eps = [Episode(observations=rng.integers(0, 256, (length + 1, *shape), dtype=np.uint8),
                   actions=rng.integers(0, 4, length).astype(np.int64),
                   rewards=rng.random(length).astype(np.float32),
                   terminations=np.zeros(length, bool), truncations=np.eye(1, length, length - 1, dtype=bool)[0],
                   source="soa" if i % 6 else "scripted", success=True) for i in range(episodes)]
    dest = root / f"img{'x'.join(map(str, shape))}-v0"
    write_dataset(dest, eps, observation_space=gym.spaces.Box(0, 255, shape, np.uint8),
                  action_space=gym.spaces.Discrete(4), env_spec=None, algorithm_name="random",
                  description="synthetic images for bench_image_ensemble", author="bench")
    return dest


def uges_run(data: ReplayData, variant: str, a, shape) -> tuple[float, float]:
    """(wall steps/s, CPU-time steps/s) of ``a.steps`` updates after a short warm-up."""
    cfg = DiscreteCQLConfig(n_critics=a.critics, n_quantiles=a.quantiles, hidden_sizes=tuple(a.hidden),
                            precision="fp32" if variant in ("old", "fp32") else "auto", seed=0)
    learner = DiscreteCQLLearner(shape, 4, cfg)
    if variant in ("old", "head"):
        stand_in = OldConvEncoder if variant == "old" else HeadOnlyEncoder
        learner.critic.encoder = stand_in(learner.critic.encoder)
        learner.target.encoder = stand_in(learner.target.encoder)
        learner.target.requires_grad_(False)
        learner.optimizer = torch.optim.Adam(learner.critic.parameters(), lr=cfg.lr, eps=cfg.adam_eps,
                                             fused=True)
    rng = np.random.default_rng(1)
    for i in range(a.warmup + a.steps):
        if i == a.warmup:
            t0, c0 = time.perf_counter(), time.process_time()
        learner.update(data.batch(rng.integers(0, data.n, a.batch)))
    return a.steps / (time.perf_counter() - t0), a.steps / (time.process_time() - c0)


def d3rlpy_run(path: Path, a) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": str(a.threads), "MKL_NUM_THREADS": str(a.threads)}
    out = subprocess.run([str(BASELINE), str(path), "--algo", "discrete-cql", "--critics", str(a.critics),
                          "--quantiles", str(a.quantiles), "--batch", str(a.batch), "--steps", str(a.steps),
                          "--warmup", str(a.warmup)], capture_output=True, text=True, check=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])["steps_per_s"]


def reference_tree(rev: str, root: Path) -> Path:
    """``uges_cli`` as it was at commit ``rev``, extracted under ``root``; returns the folder to put on
    PYTHONPATH."""
    repo = Path(__file__).resolve().parents[1]
    dest = root / f"uges-{rev}"
    dest.mkdir()
    archive = subprocess.run(["git", "-C", str(repo), "archive", rev, "uges_cli"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def process_run(code: Path, path: Path, spec: str, a) -> tuple[float, float]:
    """(wall, CPU-time) steps/s of the learner in ``code`` (a folder holding ``uges_cli``), timed in a
    fresh process by ``image_step_timer.py``."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    cmd = [sys.executable, str(Path(__file__).with_name("image_step_timer.py")), str(path), spec,
           "--threads", str(a.threads), "--steps", str(a.steps), "--warmup", str(a.warmup),
           "--critics", str(a.critics), "--quantiles", str(a.quantiles), "--hidden", *map(str, a.hidden),
           "--batch", str(a.batch)]
    out = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
                     .stdout.strip().splitlines()[-1])
    if not Path(out["code"]).resolve().is_relative_to(code.resolve()):
        raise SystemExit(f"the timer imported {out['code']}, not the uges_cli under {code}")
    return out["wall"], out["cpu"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--images", nargs="+", default=["1x48x48", "2x100x100"])
    p.add_argument("--critics", type=int, default=10)
    p.add_argument("--quantiles", type=int, default=200)
    p.add_argument("--hidden", type=int, nargs="+", default=[64])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-d3rlpy", action="store_true")
    p.add_argument("--reference", default="b4bc50f")
    p.add_argument("--no-reference", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    variants = (["old", "fp32", "auto", "head"] + ([] if a.no_reference else ["then", "now"])
                + ([] if a.no_d3rlpy else ["d3rlpy"]))
    print(f"torch {torch.__version__}, {a.threads} threads, M={a.critics}, N={a.quantiles}, head {a.hidden}, "
          f"B={a.batch}, {a.steps} steps x {a.repeats} repeats; auto = "
          f"{DiscreteCQLConfig(precision='auto').precision} -> "
          f"{__import__('uges_cli.nets.kernels.precision', fromlist=['x']).resolve_compute_dtype('auto', 'cpu')}")
    with tempfile.TemporaryDirectory() as tmp:
        trees = {} if a.no_reference else {"then": reference_tree(a.reference, Path(tmp)),
                                            "now": Path(__file__).resolve().parents[1]}
        if trees:
            print(f"then = uges_cli at {a.reference}, now = this checkout; each in a fresh process")
        for spec in a.images:
            shape = tuple(int(x) for x in spec.split("x"))
            path = image_dataset(Path(tmp), shape)
            data = ReplayData.from_dataset(path)
            wall = {v: [] for v in variants}
            cpu = {v: [] for v in variants if v != "d3rlpy"}
            for _ in range(a.repeats):
                for v in variants:
                    if v == "d3rlpy":
                        wall[v].append(d3rlpy_run(path, a))
                    elif v in trees:
                        w, c = process_run(trees[v], path, spec, a)
                        wall[v].append(w)
                        cpu[v].append(c)
                    else:
                        w, c = uges_run(data, v, a, shape)
                        wall[v].append(w)
                        cpu[v].append(c)
            med = {v: statistics.median(x) for v, x in wall.items()}
            cmed = {v: statistics.median(x) for v, x in cpu.items()}
            print(f"\nimage {spec}: steps/s, median wall (min-max) | median CPU-time")
            for v in variants:
                spread = f"({min(wall[v]):.2f}-{max(wall[v]):.2f})"
                c = f"| {cmed[v]:6.2f}" if v in cmed else "|"
                print(f"  {v:>7} {med[v]:7.2f} {spread:>15} {c}")
            print(f"  fp32/old  wall {med['fp32'] / med['old']:.2f}x  cpu {cmed['fp32'] / cmed['old']:.2f}x")
            print(f"  auto/old  wall {med['auto'] / med['old']:.2f}x  cpu {cmed['auto'] / cmed['old']:.2f}x")
            if trees:
                print(f"  now/then  wall {med['now'] / med['then']:.2f}x  cpu {cmed['now'] / cmed['then']:.2f}x"
                      f"  (the whole step against the code at {a.reference})")
            share = (1 / med["head"]) / (1 / med["auto"])
            print(f"  head share of an auto step (heads, targets, losses, Adam; wall): {100 * share:.0f}%; "
                  f"CNN: auto {1000 / med['auto'] - 1000 / med['head']:.1f} ms, "
                  f"old {1000 / med['old'] - 1000 / med['head']:.1f} ms per step")
            if "d3rlpy" in med:
                print(f"  fp32/d3rlpy {med['fp32'] / med['d3rlpy']:.2f}x  auto/d3rlpy {med['auto'] / med['d3rlpy']:.2f}x"
                      f"  old/d3rlpy {med['old'] / med['d3rlpy']:.2f}x (wall)")
            sys.stdout.flush()


if __name__ == "__main__":
    main()
