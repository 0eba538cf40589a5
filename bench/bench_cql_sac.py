"""Gradient steps/s of uges's CQL-SAC against d3rlpy's CQL (run by hand, not in CI).

    python bench/bench_cql_sac.py [--critics 10] [--batch 256] [--threads 1] [--rounds 16] [--steps 1]

Side by side in one run, on the same Minari dataset (a HalfCheetah-v5 5:1 mix of
random-policy episodes) and the same configuration (M critics, batch 256, 10
sampled actions, hidden [256, 256], d3rlpy's CQL defaults for the rest: actor /
critic / temperature / alpha lr 1e-4 / 3e-4 / 1e-4 / 1e-4, conservative weight 5,
deterministic backup from the ensemble min):

  ref fp32    the previous implementation (``sampled_pass="autograd"``), float32
  fp32        today's (``sampled_pass="auto"``: the chunked pass of ``nets.chunked``
              on CPU), ``--precision fp32``
  ref auto    the previous implementation, ``--precision auto``
  auto        today's, ``--precision auto`` (bf16 on CPUs with AVX512-BF16/AMX)
  d3rlpy      ../shared/tools/d3rlpy-baseline --algo cql (its own venv; sampling + update)

Every uges figure times the training loop's hot path: UGES sampler + batch
indexing + ``learner.update``; d3rlpy's, its batch sampling + ``update``. Both
sides run with --threads torch threads. All five are built once and then stepped
in --rounds rounds of --steps steps each, one after another (d3rlpy in a process
of its own kept alive between rounds), so that the two sides of every ratio ran
seconds apart; each ratio is the median of the per-round ratios. Wall-clock and
CPU-time (of the stepping thread) figures are both printed: on a loaded machine
the second is less disturbed by descheduling. Only the ratios mean anything on a
shared machine: the load average is printed before and after. The last line
compares each column with the arithmetic ceiling, the step's matmul FLOPs at the
matmul rate measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.data.replay import ReplayData
from uges_cli.nets.kernels.precision import cpu_has_fast_bf16
from uges_cli.run.run_dir import RunDir
from uges_cli.sampling import Threshold, make_sampler

BASELINE = Path(__file__).resolve().parents[2] / "shared" / "tools" / "d3rlpy-baseline"

# column -> (precision, sampled_pass) of the uges runs
UGES_RUNS = {
    "ref fp32": ("fp32", "autograd"),
    "fp32": ("fp32", "auto"),
    "ref auto": ("auto", "autograd"),
    "auto": ("auto", "auto"),
}


def make_dataset(root: Path) -> Path:
    """A HalfCheetah-v5 5:1 mix of random-policy episodes (10 as D_SOA, 2 as D_H; 12,000 steps)."""
    run = RunDir(root)
    collect(CollectConfig(env="HalfCheetah-v5", policy="random", episodes=10, seed=0, name="soa"), run)
    collect(CollectConfig(env="HalfCheetah-v5", policy="random", episodes=2, seed=1, name="expert"), run)
    mix(MixConfig(soa="soa", expert="expert", ratio="5:1"), run)
    return run.find_dataset("mix")


def machine() -> str:
    """CPU model, cores, bf16 support and torch build, in one line."""
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{model}, {os.cpu_count()} logical cores, fast bf16 (AVX512-BF16/AMX): "
            f"{'yes' if cpu_has_fast_bf16() else 'no'}, torch {torch.__version__}")


def load() -> str:
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average unknown"


def step_gflop(critics: int, batch: int, obs_dim: int, act_dim: int, hidden: tuple[int, int] = (256, 256),
               n: int = 10) -> tuple[float, float]:
    """Matmul GFLOP of one CQL-SAC step, ``(in the sampled pass's hidden layers, the rest)``.

    Counts the critics' dense layers (forward, backward without the input layer's input
    gradient) on the ``3 n B`` sampled and ``B`` data rows, the target critics' forward
    and the actor step's pass through the critics (input gradients only); the actor's
    own MLP is a few percent and left out.
    """
    h1, h2 = hidden
    k = obs_dim + act_dim
    hidden_fwd = 2 * (k * h1 + h1 * h2)  # per row and member
    hidden_bwd = 2 * (k * h1 + 2 * h1 * h2)
    last_fwd, last_bwd = 2 * h2, 4 * h2
    rows = 3 * n * batch
    sampled_hidden = rows * critics * (hidden_fwd + hidden_bwd)
    rest = (rows * critics * (last_fwd + last_bwd)
            + batch * critics * (hidden_fwd + hidden_bwd + last_fwd + last_bwd)  # data rows
            + batch * critics * (hidden_fwd + last_fwd)  # targets
            + batch * critics * 2 * (hidden_fwd + last_fwd))  # actor: forward + input gradients
    return sampled_hidden / 1e9, rest / 1e9


def matmul_gflops(dtype: torch.dtype, reps: int = 20) -> float:
    """This moment's rate of the chunked pass's typical matmul, ``[512, 256] @ [256, 256]``."""
    a, b = torch.randn(512, 256).to(dtype), torch.randn(256, 256).to(dtype)
    torch.mm(a, b)
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b)
    return reps * 2 * 512 * 256 * 256 / (time.perf_counter() - t0) / 1e9


class UgesRun:
    """One uges configuration, built once; :meth:`steps` times the training loop's hot path."""

    def __init__(self, data: ReplayData, critics: int, batch: int, precision: str, sampled_pass: str,
                 warmup: int):
        space = data.reader.action_space
        cfg = CQLSACConfig(n_critics=critics, precision=precision, sampled_pass=sampled_pass, seed=0)
        self.data = data
        self.learner = CQLSACLearner(data.observations.shape[1], space.low, space.high, cfg)
        self.sampler = make_sampler("uges", data.roles.soa, data.roles.expert, batch, 0,
                                    threshold=Threshold.parse("auto"))
        self.steps(warmup)

    def steps(self, n: int) -> tuple[float, float]:
        """``(wall s, CPU s)`` of ``n`` steps: sampler + batch indexing + ``learner.update``."""
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(n):
            m = self.learner.update(self.data.batch(self.sampler.next_batch()))
            self.sampler.observe(m["sigma"])
        return time.perf_counter() - t0, time.thread_time() - c0


# Run by the d3rlpy-baseline tool's own venv: its dataset loading and CQLConfig, but kept
# alive between rounds (one line on stdin = that many steps) so that its steps interleave
# with uges's a few at a time instead of one whole process run after another.
PEER = r"""
import glob, json, os, sys, time
import h5py, numpy as np, torch, d3rlpy, structlog
from d3rlpy.constants import ActionSpace
from d3rlpy.dataset import MDPDataset
structlog.configure(logger_factory=structlog.PrintLoggerFactory(file=sys.stderr))
root, critics, batch, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(threads)
obs, act, rew, term, tout = [], [], [], [], []
with h5py.File(glob.glob(os.path.join(root, "data", "*.hdf5"))[0], "r") as f:
    for k in sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_")[1])):
        g = f[k]; T = len(g["actions"])
        obs.append(g["observations"][()][:T]); act.append(g["actions"][()])
        rew.append(g["rewards"][()].reshape(-1, 1))
        te = g["terminations"][()].astype(np.float32).reshape(-1, 1)
        tr = g["truncations"][()].astype(np.float32).reshape(-1, 1)
        if te[-1, 0] == 0 and tr[-1, 0] == 0:
            tr[-1, 0] = 1.0
        term.append(te); tout.append(tr)
ds = MDPDataset(np.concatenate(obs).astype(np.float32), np.concatenate(act), np.concatenate(rew).astype(np.float32),
                np.concatenate(term), timeouts=np.concatenate(tout), action_space=ActionSpace.CONTINUOUS)
torch.manual_seed(0); np.random.seed(0)
algo = d3rlpy.algos.CQLConfig(batch_size=batch, n_critics=critics).create(device="cpu:0")
algo.build_with_dataset(ds)
print(json.dumps({"version": d3rlpy.__version__, "torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
for line in sys.stdin:
    n = int(line)
    t0, c0 = time.perf_counter(), time.thread_time()
    for _ in range(n):
        algo.update(ds.sample_transition_batch(batch))
    print(json.dumps({"wall": time.perf_counter() - t0, "cpu": time.thread_time() - c0}), flush=True)
"""


class D3rlpyRun:
    """d3rlpy 2.8.1 ``CQL`` (its defaults; ``n_critics``, ``batch_size`` set) in a process of its own."""

    def __init__(self, path: Path, critics: int, batch: int, threads: int, warmup: int):
        venv = Path(os.environ.get("D3RLPY_VENV", Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                                   / "uges" / "d3rlpy-baseline-venv"))
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        if not (venv / "bin" / "python").exists():  # the tool makes its venv on first use
            subprocess.run([str(BASELINE), str(path), "--algo", "cql", "--steps", "1", "--warmup", "0"],
                           check=True, env=env, capture_output=True)
        self.proc = subprocess.Popen([str(venv / "bin" / "python"), "-c", PEER, str(path), str(critics),
                                      str(batch), str(threads)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, env=env)
        self.info = json.loads(self.proc.stdout.readline())
        assert self.info["threads"] == threads, self.info
        self.steps(warmup)

    def steps(self, n: int) -> tuple[float, float]:
        """``(wall s, CPU s)`` of ``n`` steps: d3rlpy's batch sampling + ``algo.update``."""
        self.proc.stdin.write(f"{n}\n")
        self.proc.stdin.flush()
        rec = json.loads(self.proc.stdout.readline())
        return rec["wall"], rec["cpu"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--critics", type=int, nargs="+", default=[10])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=16, help="rounds; each runs every column for --steps steps")
    p.add_argument("--steps", type=int, default=None, help="timed steps per column and round [default: 10 / M, at least 1]")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-d3rlpy", action="store_true", help="uges columns only (no peer ratio)")
    p.add_argument("--dataset", type=Path, default=None, help="a mix made by uges; default: build one")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        path = a.dataset or make_dataset(Path(tmp))
        data = ReplayData.from_dataset(path)
        auto = CQLSACConfig(precision="auto").compute_dtype()
        print(f"machine: {machine()}")
        print(f"config: CQL-SAC, batch {a.batch}, 10 sampled actions, hidden [256, 256], UGES sampler, "
              f"{a.threads} torch thread(s) on both sides; --precision auto = {str(auto).replace('torch.', '')}")
        print(f"dataset {path.name}: {data.n} transitions, obs {tuple(data.observations.shape[1:])}, "
              f"actions {tuple(data.actions.shape[1:])}; {load()}")
        cols = [*UGES_RUNS, *([] if a.no_d3rlpy else ["d3rlpy"])]
        ratios = [("fp32", "ref fp32"), ("auto", "ref auto")]
        if not a.no_d3rlpy:
            ratios = [("fp32", "d3rlpy"), ("auto", "d3rlpy"), ("ref fp32", "d3rlpy"), *ratios]
        for m in a.critics:
            steps = a.steps or max(1, 10 // m)
            runs = {col: UgesRun(data, m, a.batch, prec, how, a.warmup) for col, (prec, how) in UGES_RUNS.items()}
            if not a.no_d3rlpy:
                runs["d3rlpy"] = D3rlpyRun(path, m, a.batch, a.threads, a.warmup)
            wall: dict[str, list[float]] = {c: [] for c in cols}
            cpu: dict[str, list[float]] = {c: [] for c in cols}
            rates: dict[str, list[float]] = {"fp32": [], "bf16": []}
            for _ in range(a.rounds):
                rates["fp32"].append(matmul_gflops(torch.float32))
                rates["bf16"].append(matmul_gflops(torch.bfloat16))
                for col in cols:
                    w, c = runs[col].steps(steps)
                    wall[col].append(steps / w)
                    cpu[col].append(steps / c)
            if not a.no_d3rlpy:
                runs["d3rlpy"].close()
                print(f"M = {m}: d3rlpy {runs['d3rlpy'].info['version']} on torch {runs['d3rlpy'].info['torch']}; "
                      f"{a.rounds} rounds x {steps} steps per column, interleaved")
            for label, res in (("steps/s (wall clock)", wall), ("steps/s (CPU time of the stepping thread)", cpu)):
                med = {k: statistics.median(v) for k, v in res.items()}
                # the median of per-round ratios: both sides of a ratio ran seconds apart
                rat = {f"{x}/{y}": statistics.median(u / v for u, v in zip(res[x], res[y])) for x, y in ratios}
                print(f"  {label}, median over rounds:")
                print("    " + "  ".join(f"{c} {med[c]:.2f}" for c in cols))
                print("    ratios (median of per-round ratios): "
                      + "  ".join(f"{k} {v:.2f}x" for k, v in rat.items()), flush=True)
                if res is wall:
                    print("    per round: " + json.dumps({k: [round(x, 2) for x in v] for k, v in res.items()}))
            # the arithmetic ceiling: the step's matmuls at this machine's measured matmul rate
            med = {k: statistics.median(v) for k, v in wall.items()}
            low_gf, rest_gf = step_gflop(m, a.batch, data.observations.shape[1], data.actions.shape[1])
            r32, r16 = (statistics.median(rates[k]) for k in ("fp32", "bf16"))
            ceil32 = 1 / ((low_gf + rest_gf) / r32)
            ceil_auto = ceil32 if auto == torch.float32 else 1 / (low_gf / r16 + rest_gf / r32)
            print(f"  matmuls {low_gf + rest_gf:.1f} GFLOP/step ({low_gf:.1f} in the sampled pass's hidden layers); "
                  f"[512,256]x[256,256] ran at {r32:.0f} GFLOP/s fp32, {r16:.0f} bf16 (wall clock) -> ceiling about "
                  f"{ceil32:.2f} steps/s fp32 (fp32 at {med['fp32'] / ceil32:.0%}, ref fp32 at "
                  f"{med['ref fp32'] / ceil32:.0%}"
                  + ("" if a.no_d3rlpy else f", d3rlpy at about {med['d3rlpy'] / ceil32:.0%}")
                  + f"), {ceil_auto:.2f} auto (auto at {med['auto'] / ceil_auto:.0%})", flush=True)
        print(load())


if __name__ == "__main__":
    main()
