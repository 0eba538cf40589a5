"""Benchmark ``uges mix`` against a plain copy of the same amount of data.

Run by hand (not collected by pytest)::

    python bench/bench_mix.py --steps 1000000
    python bench/bench_mix.py --soa RUN/datasets/soa-v0 --expert RUN/datasets/expert-v0 \
        --soa-trajectories 10000 --expert-trajectories 2500 --include-unsuccessful --only-mix

With ``--soa``/``--expert`` the sources are existing datasets (the paper-scale
Monolith run's, say) instead of synthetic ones. ``--reference COMMIT`` (default
fc4fcb6) runs the mix, and the plain copy, with that commit's ``uges_cli`` too
(extracted with ``git archive``, put first on PYTHONPATH): "before" beside "after"
in one run, with a check that both wrote the same content hash.

Builds synthetic HalfCheetah-shaped source datasets under /tmp (spaces from
``gymnasium.make("HalfCheetah-v5")``: observations 17 float64, actions 6 float32;
1000-step episodes of random numbers, a fifth of them marked unsuccessful so
the selection has something to skip), then measures, each in its own
subprocess so that peak memory is that operation's alone (our operations
report their own ``RUSAGE_SELF`` peak; ``cp`` is read through ``os.wait4``):

* ``mix 5:1``: ``commands.mix.mix`` of the SOA and expert sources, about
  ``--steps`` steps in the output;
* ``plain copy``: every episode of the mix's output read with ``DatasetReader``
  and written with ``write_dataset`` (same reader and writer, no selection);
* ``cp -r``: the file system's copy of the same folder.

Each is run ``--repeat`` times; the table shows the fastest run and the largest
peak RSS of the child. ``python + imports`` is a
child that only imports what the others import: the floor of every peak. The
aim (issue 4): mix within about 2x the plain copy, memory bounded by a chunk of
episodes, not by the dataset. Everything written is deleted at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EPISODE_STEPS = 1000
UNSUCCESSFUL_EVERY = 5  # every 5th source episode is unsuccessful
RATIO = (5, 1)


# --------------------------------------------------------------------------- child operations


def _imports():
    import gymnasium as gym
    import h5py  # noqa: F401
    import minari  # noqa: F401  (uges imports it lazily; import it here so every child pays the same)

    import uges_cli.envs  # noqa: F401
    from uges_cli.commands.mix import MixConfig, mix
    from uges_cli.data.minari_read import open_dataset
    from uges_cli.data.minari_write import write_dataset
    from uges_cli.run.run_dir import RunDir

    return gym, MixConfig, mix, open_dataset, write_dataset, RunDir


def _op_make(dest: str, episodes: int, seed: int) -> dict:
    """Write a synthetic HalfCheetah-shaped dataset of ``episodes`` 1000-step episodes (streamed)."""
    import numpy as np

    from uges_cli.data.episodes import Episode

    gym, _, _, _, write_dataset, _ = _imports()
    env = gym.make("HalfCheetah-v5")
    obs_space, act_space = env.observation_space, env.action_space
    rng = np.random.default_rng(seed)

    def gen():
        for i in range(episodes):
            T = EPISODE_STEPS
            yield Episode(
                observations=rng.standard_normal((T + 1, *obs_space.shape)),  # float64 like the env
                actions=rng.uniform(-1, 1, (T, *act_space.shape)).astype(np.float32),
                rewards=rng.standard_normal(T),
                terminations=np.zeros(T, dtype=bool),
                truncations=np.arange(T) == T - 1,
                source=Path(dest).name.split("-")[0],
                success=(i % UNSUCCESSFUL_EVERY) != UNSUCCESSFUL_EVERY - 1,
                seed=seed * 100000 + i,
            )

    write_dataset(Path(dest), gen(), observation_space=obs_space, action_space=act_space, env_spec=env.spec,
                  algorithm_name="synthetic", description="bench_mix synthetic data")
    return {}


def _op_copy(src: str, dest: str) -> dict:
    _, _, _, open_dataset, write_dataset, _ = _imports()
    t0 = time.perf_counter()
    r = open_dataset(Path(src))
    _, stats = write_dataset(Path(dest), r.iter_episodes(), observation_space=r.observation_space,
                             action_space=r.action_space, env_spec=r.env_spec, algorithm_name="copy",
                             description="bench_mix plain copy")
    return {"seconds": time.perf_counter() - t0, "steps": stats.steps, "episodes": stats.episodes}


def _op_mix(soa: str, expert: str, run: str, expert_trajectories: int, soa_trajectories: int = 0,
            include_unsuccessful: int = 0, name: str = "mix") -> dict:
    _, MixConfig, mix, _, _, RunDir = _imports()
    t0 = time.perf_counter()
    cfg = MixConfig(soa=soa, expert=expert, ratio=None if soa_trajectories else f"{RATIO[0]}:{RATIO[1]}",
                    soa_trajectories=soa_trajectories or None, include_unsuccessful=bool(include_unsuccessful),
                    expert_trajectories=[expert_trajectories], name=name, force=True)
    (res,) = mix(cfg, RunDir(Path(run)))
    return {"seconds": time.perf_counter() - t0, "steps": res.stats.steps, "episodes": res.stats.episodes,
            "path": str(res.path), "hash": res.content_hash, "module": __import__("uges_cli").__file__}


def _op_idle() -> dict:
    _imports()
    return {"seconds": 0.0}


OPS = {"make": _op_make, "copy": _op_copy, "mix": _op_mix, "idle": _op_idle}


# --------------------------------------------------------------------------- parent


def measure(argv: list[str], pythonpath: Path | None = None) -> dict:
    """Run one of our operations as a child: its wall time and its report (time, peak RSS in MiB).

    The child measures its own peak (``RUSAGE_SELF``), so no earlier child's peak leaks in.
    ``pythonpath``: a folder holding another ``uges_cli`` (the reference), put first.
    """
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    out, errs = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{errs.decode()[-2000:]}")
    report = json.loads(out.decode().strip().splitlines()[-1]) if out.strip() else {}
    return {"wall": wall, **report}


def child(op: str, *args: str) -> list[str]:
    return [sys.executable, __file__, "--op", op, *args]


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def reference_tree(commit: str, into: Path) -> Path:
    """``uges_cli`` as it was at ``commit``, extracted under ``into`` (for PYTHONPATH)."""
    repo = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "-C", str(repo), "archive", commit, "uges_cli"], capture_output=True, check=True)
    into.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1_000_000, help="about this many steps in the mix and the copy")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each measured operation")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    ap.add_argument("--soa", type=Path, help="an existing SOA dataset (instead of synthetic sources)")
    ap.add_argument("--expert", type=Path, help="an existing expert dataset (with --soa)")
    ap.add_argument("--soa-trajectories", type=int, default=0, help="with --soa: SOA trajectories (0: by the ratio)")
    ap.add_argument("--expert-trajectories", type=int, default=0, help="with --soa: expert trajectories")
    ap.add_argument("--include-unsuccessful", action="store_true")
    ap.add_argument("--only-mix", action="store_true", help="skip the plain copy and cp -r rows")
    ap.add_argument("--reference", default="fc4fcb6", help="commit whose uges_cli is 'before' ('' for none)")
    ap.add_argument("--op", nargs="+", help=argparse.SUPPRESS)  # internal: run one operation as a child
    args = ap.parse_args()
    if args.op:
        name, *rest = args.op
        fn = OPS[name]
        conv = [int(x) if x.isdigit() else x for x in rest]
        report = fn(*conv)
        import resource

        report["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
        print(json.dumps(report))
        return
    if (args.soa is None) != (args.expert is None):
        raise SystemExit("give both --soa and --expert, or neither")

    tmp = Path(tempfile.mkdtemp(prefix="uges-bench-mix-", dir="/tmp"))
    try:
        run = tmp / "run"
        sides: list[tuple[str, Path | None]] = [("", None)]
        if args.reference:
            sides.insert(0, (f" (before, {args.reference})", reference_tree(args.reference, tmp / "reference")))
        if args.soa is not None:
            soa, expert = args.soa.absolute(), args.expert.absolute()
            k, n_soa, inc = args.expert_trajectories, args.soa_trajectories, int(args.include_unsuccessful)
            if k <= 0:
                raise SystemExit("--expert-trajectories is needed with --soa")
            sources = f"sources {soa} and {expert}"
        else:
            soa, expert, k = _build_sources(run, args.steps)
            n_soa, inc, sources = 0, 0, ""
        rows: dict[str, list[dict]] = {"python + imports": []}
        for label, _ in sides:
            rows[f"mix{label}"] = []
            if not args.only_mix:
                rows[f"plain copy{label}"] = []
        if not args.only_mix:
            rows["cp -r"] = []
        mixed = run / "datasets" / "mix-v0"
        for rep in range(args.repeat):
            rows["python + imports"].append(measure(child("idle")))
            for label, pythonpath in sides:
                r = measure(child("mix", str(soa), str(expert), str(run), str(k), str(n_soa), str(inc)), pythonpath)
                expected = pythonpath or Path(__file__).resolve().parents[1]
                if not Path(r["module"]).resolve().is_relative_to(expected.resolve()):
                    raise SystemExit(f"the mix child imported {r['module']}, not the uges_cli under {expected}")
                rows[f"mix{label}"].append(r)
                if not args.only_mix:
                    copy_dest = tmp / f"copy-{rep}" / "copy-v0"
                    rows[f"plain copy{label}"].append(measure(child("copy", str(mixed), str(copy_dest)), pythonpath))
                    shutil.rmtree(copy_dest.parent)
            if not args.only_mix:
                cp_dest = tmp / f"cp-{rep}"
                rows["cp -r"].append(measure_cp(mixed, cp_dest))
                shutil.rmtree(cp_dest)
            print(f"  run {rep + 1}/{args.repeat} done", file=sys.stderr)

        m = rows["mix"][0]
        size = _du(mixed) / 2**20
        print(f"\nmix output: {m['episodes']} episodes, {m['steps']:,} steps, {size:.0f} MiB on disk"
              f"{'; ' + sources if sources else ''}")
        hashes = {r["hash"] for name, rs in rows.items() if name.startswith("mix") for r in rs}
        print("content hash of every mix:", "the same" if len(hashes) == 1 else f"DIFFERENT {sorted(hashes)}")
        base_name = "plain copy" if "plain copy" in rows else "mix"
        base_t = min(r.get("seconds", r["wall"]) for r in rows[base_name])
        print(f"{'operation':<30} {'time s':>8} {'wall s':>8} {'peak RSS MiB':>13} {'time / ' + base_name:>16}")
        for name, rs in rows.items():
            t = min(r.get("seconds", r["wall"]) for r in rs)
            wall = min(r["wall"] for r in rs)
            rss = max(r["rss_mib"] for r in rs)
            ratio = "" if name == "python + imports" else f"{t / base_t:.2f}x"
            print(f"{name:<30} {t:>8.2f} {wall:>8.2f} {rss:>13.0f} {ratio:>16}")
        print("time: the operation itself (cp -r: its wall time); wall: the whole child, Python start-up included")
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def _build_sources(run: Path, steps: int) -> tuple[Path, Path, int]:
    """Synthetic HalfCheetah-shaped SOA and expert sources for a mix of about ``steps`` steps,
    and the mix's successful expert trajectories."""
    a, b = RATIO
    mix_episodes = max(steps // EPISODE_STEPS, a + b)
    k = max(mix_episodes * b // (a + b), 1)  # successful expert trajectories in the mix
    n = k * a // b
    keep = (UNSUCCESSFUL_EVERY - 1) / UNSUCCESSFUL_EVERY
    soa_eps, expert_eps = int(n / keep) + UNSUCCESSFUL_EVERY, int(k / keep) + UNSUCCESSFUL_EVERY
    soa, expert = run / "datasets" / "soa-v0", run / "datasets" / "human-v0"
    print(f"building sources under {run}: soa {soa_eps} episodes, expert {expert_eps} episodes "
          f"of {EPISODE_STEPS} steps (HalfCheetah-v5 spaces)...", file=sys.stderr)
    t0 = time.perf_counter()
    measure(child("make", str(soa), str(soa_eps), "1"))
    measure(child("make", str(expert), str(expert_eps), "2"))
    print(f"  built in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return soa, expert, k


def measure_cp(src: Path, dest: Path) -> dict:
    """``cp -r``, timed, with its peak RSS from ``os.wait4``."""
    t0 = time.perf_counter()
    pid = os.spawnvp(os.P_NOWAIT, "cp", ["cp", "-r", str(src), str(dest)])
    _, status, usage = os.wait4(pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"cp -r {src} {dest} failed")
    return {"wall": wall, "seconds": wall, "rss_mib": usage.ru_maxrss / 1024}


if __name__ == "__main__":
    main()
