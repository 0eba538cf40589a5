"""SIGKILL each long-running command at seeded random moments; the rerun must give the same result.

For ``collect --policy soa`` (tiny agent budget), ``mix``, ``train`` and
``uges run`` (the smoke recipe, shrunk with ``--set``), a run killed with
SIGKILL and then rerun the way the README says (a plain rerun; ``train
--resume``) must end with every HDF5 array and attribute, every checkpoint
tensor, every metrics line (timings aside) and every JSON output equal to an
uninterrupted run's, and no temporary output left behind.

The kill moment is drawn from a seeded generator after a marker of real work
appears (a temporary dataset folder, a metrics line, a checkpoint), so it lands
in the middle of the work rather than during start-up.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from run_compare import clean, h5_items, tensors

UGES = [sys.executable, "-c", "from uges_cli.cli import main; main()"]
SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
#: Keys whose values differ between runs by nature (clocks, paths, the command line).
VOLATILE = {"time", "steps_per_s", "created", "date", "elapsed_s", "wall_s", "path", "run_dir", "seconds",
            "started", "finished", "duration_s", "argv", "dataset_path", "train_dir", "git_commit",
            "train_seconds"}
SEED = 14


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MUJOCO_GL="egl", COLUMNS="200")
    env.pop("MINARI_DATASETS_PATH", None)
    return env


def uges(*args, check=True):
    r = subprocess.run([*UGES, *args], capture_output=True, text=True, env=_env(), timeout=600)
    if check:
        assert r.returncode == 0, f"uges {' '.join(args)} -> {r.returncode}\n{r.stderr[-3000:]}"
    return r


def killed(args, marker, rng, max_delay=0.3):
    """Start ``uges ARGS``, wait for ``marker()`` to be true, sleep a seeded random moment, SIGKILL.

    Returns True when the kill landed (the process was still running).
    """
    proc = subprocess.Popen([*UGES, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(),
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while proc.poll() is None and not marker() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(rng.uniform(0, max_delay))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return True
        return False
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


# --------------------------------------------------------------------------- comparison


def assert_same_run(a: Path, b: Path, skip=("manifest.json",)):
    """Every output file of ``a`` exists in ``b`` with equal content (timings and paths aside), and vice versa."""
    def files(root):
        return {p.relative_to(root) for p in root.rglob("*")
                if p.is_file() and p.name not in skip and p.name != ".lock" and p.suffix not in (".png", ".svg", ".pdf", ".md")}

    fa, fb = files(a), files(b)
    assert fa == fb, f"files differ: only in A {sorted(map(str, fa - fb))}, only in B {sorted(map(str, fb - fa))}"
    assert not [p for p in fb if any(part.startswith(".") and part.endswith((".tmp", ".old")) for part in p.parts)]
    for rel in sorted(fa):
        pa, pb = a / rel, b / rel
        if rel.suffix == ".hdf5":
            ia, ib = h5_items(pa), h5_items(pb)
            assert set(ia) == set(ib), rel
            for k in ia:
                (xa, aa), (xb, ab) = ia[k], ib[k]
                assert clean(aa, a, VOLATILE, drop_rates=True) == clean(ab, b, VOLATILE, drop_rates=True), f"{rel}:{k} attrs"
                if xa is not None:
                    assert xa.dtype == xb.dtype and np.array_equal(xa, xb, equal_nan=xa.dtype.kind == "f"), f"{rel}:{k}"
        elif rel.suffix == ".pt":
            ta, tb = dict(tensors(torch.load(pa, weights_only=True))), dict(tensors(torch.load(pb, weights_only=True)))
            assert set(ta) == set(tb), rel
            for k in ta:
                assert ta[k].dtype == tb[k].dtype and torch.equal(ta[k], tb[k]), f"{rel}:{k}"
        elif rel.suffix == ".jsonl":
            la = [clean(json.loads(x), a, VOLATILE, drop_rates=True) for x in pa.read_text().splitlines() if x.strip()]
            lb = [clean(json.loads(x), b, VOLATILE, drop_rates=True) for x in pb.read_text().splitlines() if x.strip()]
            assert la == lb, f"{rel}: first differing line {next(i for i, (x, y) in enumerate(zip(la + [None], lb + [None])) if x != y)}"
        elif rel.suffix == ".json":
            assert clean(json.loads(pa.read_text()), a, VOLATILE, drop_rates=True) == clean(json.loads(pb.read_text()), b, VOLATILE, drop_rates=True), rel
        elif rel.suffix == ".csv":
            assert pa.read_text() == pb.read_text(), rel


def _temps(root: Path):
    return [p for p in root.rglob(".*") if p.name.endswith((".tmp", ".old"))]


# --------------------------------------------------------------------------- the commands


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """A run with two small Monolith datasets (made in-process: a CLI start costs seconds)."""
    from conftest import make_episode, write_synthetic

    run = tmp_path_factory.mktemp("src") / "run"
    rng = np.random.default_rng(0)
    soa = [make_episode(rng, int(rng.integers(5, 30)), obs_shape=(7,), source="soa", success=bool(i % 2))
           for i in range(12)]
    expert = [make_episode(rng, int(rng.integers(5, 15)), obs_shape=(7,), source="human") for _ in range(3)]
    write_synthetic(run / "datasets" / "soa-v0", soa)
    write_synthetic(run / "datasets" / "expert-v0", expert)
    return run


def _copy_run(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest)
    return dest


def test_mix_killed_then_rerun(sources, tmp_path):
    rng = random.Random(SEED)
    args = ["mix", "--soa", "soa", "--expert", "expert", "--ratio", "2:1", "--expert-trajectories", "1,2",
            "--include-unsuccessful", "--seed", "0"]
    ref = _copy_run(sources, tmp_path / "ref")
    uges(*args, "--run-dir", str(ref))
    landed = 0
    for i in range(3):
        run = _copy_run(sources, tmp_path / f"k{i}")
        ds = run / "datasets"
        landed += killed([*args, "--run-dir", str(run)], lambda: any(p.name.startswith(".mix") for p in ds.iterdir()), rng,
                         max_delay=0.05)
        uges(*args, "--run-dir", str(run))  # a plain rerun: the dead process's temporary folder goes
        assert _temps(run) == []
        assert_same_run(ref, run)
    assert landed >= 1, "no kill landed while mix was writing"


TRAIN = ["train", "--dataset", "soa", "--sampler", "naive", "--steps", "150", "--critics", "2", "--quantiles", "4",
         "--hidden", "16,16", "--batch-size", "16", "--target-update", "40", "--eval-every", "0",
         "--eval-episodes", "1", "--log-every", "20", "--checkpoint-every", "50", "--name", "t", "--threads", "1"]


def _metrics_lines(run: Path) -> int:
    p = run / "train" / "t" / "metrics.jsonl"
    return len(p.read_text().splitlines()) if p.exists() else 0


@pytest.fixture(scope="module")
def train_ref(sources, tmp_path_factory):
    """The uninterrupted training run every killed one is compared with."""
    ref = _copy_run(sources, tmp_path_factory.mktemp("train") / "ref")
    uges(*TRAIN, "--run-dir", str(ref))
    return ref


def test_train_killed_then_resumed_matches_including_metrics(sources, train_ref, tmp_path):
    # checkpoint_every (50) is not a multiple of log_every (20): the step-60 line
    # averages steps 41-60 in both runs, across the resume at step 50.
    rng = random.Random(SEED + 1)
    run = _copy_run(sources, tmp_path / "k")
    ckpt = run / "train" / "t" / "checkpoints" / "0000050.pt"
    assert killed([*TRAIN, "--run-dir", str(run)], ckpt.exists, rng, max_delay=0.2)
    uges(*TRAIN, "--resume", "--run-dir", str(run))
    assert _temps(run) == []
    assert_same_run(train_ref, run)


def test_train_resumed_after_its_last_step_adds_nothing(sources, tmp_path):
    # The state a kill leaves between the final checkpoint and the end of the command (the final
    # evaluation may already be in metrics.jsonl): resuming reuses that evaluation, not a second line.
    run = _copy_run(sources, tmp_path / "done")
    uges(*TRAIN, "--run-dir", str(run))
    finished = _copy_run(run, tmp_path / "finished")
    uges(*TRAIN, "--resume", "--run-dir", str(run))
    assert_same_run(finished, run)


def test_train_killed_then_resumed_in_a_moved_run_directory(sources, train_ref, tmp_path):
    run = _copy_run(sources, tmp_path / "here")
    last = run / "train" / "t" / "last.pt"  # a checkpoint to resume from, not a folder to restart
    assert killed([*TRAIN, "--run-dir", str(run)], last.exists, random.Random(SEED + 3), max_delay=0.0)
    moved = tmp_path / "elsewhere" / "run"
    shutil.move(run, moved)
    uges(*TRAIN, "--resume", "--run-dir", str(moved))
    assert_same_run(train_ref, moved)


def test_train_killed_before_its_first_checkpoint_reruns_plainly(sources, train_ref, tmp_path):
    rng = random.Random(SEED + 2)
    ref = train_ref
    for i, rerun in enumerate([[], ["--resume"]]):
        run = _copy_run(sources, tmp_path / f"k{i}")
        killed([*TRAIN, "--run-dir", str(run)], lambda: _metrics_lines(run) >= 1, rng, max_delay=0.0)
        assert not (run / "train" / "t" / "last.pt").exists(), "the kill came too late for this test"
        uges(*TRAIN, *rerun, "--run-dir", str(run))
        assert_same_run(ref, run)


SOA = ["collect", "--policy", "soa", "--agent-steps", "3000", "--target", "0.9", "--episodes", "3", "--seed", "0"]


def test_collect_soa_killed_during_agent_training_then_rerun(tmp_path):
    rng = random.Random(SEED + 3)
    ref = tmp_path / "ref"
    uges(*SOA, "--run-dir", str(ref))
    run = tmp_path / "k"
    marker = run / "agents" / "soa" / "metrics.jsonl"  # the agent's first training line
    assert killed([*SOA, "--run-dir", str(run)], marker.exists, rng, max_delay=1.0)
    assert not (run / "datasets" / "soa-v0").exists(), "the kill came too late for this test"
    uges(*SOA, "--run-dir", str(run))
    assert _temps(run) == []
    assert_same_run(ref, run)
    # agent.pt holds no timings: the same bytes (the sha256 recorded with the dataset is compared above)
    agent = Path("agents") / "soa" / "agent.pt"
    assert (ref / agent).read_bytes() == (run / agent).read_bytes()


RUN_SET = ["--set", "train.steps=60", "--set", "train.samplers=[\"uges\"]", "--set", "mix.expert_trajectories=[1]",
           "--set", "train.eval_every=0", "--set", "train.checkpoint_every=30", "--set", "report.n_boot=20"]


def test_uges_run_smoke_killed_then_rerun(tmp_path):
    rng = random.Random(SEED + 4)
    ref = tmp_path / "ref"
    uges("run", str(SMOKE), *RUN_SET, "--run-dir", str(ref))
    run = tmp_path / "k"
    ckpt_dir = run / "train"
    killed(["run", str(SMOKE), *RUN_SET, "--run-dir", str(run)],
           lambda: ckpt_dir.exists() and any(ckpt_dir.rglob("*.pt")), rng, max_delay=0.5)
    uges("run", str(SMOKE), *RUN_SET, "--run-dir", str(run))
    assert _temps(run) == []
    assert_same_run(ref, run, skip=("manifest.json", "recipe.json"))


def _drop_manifest_entries(run: Path, command: str) -> None:
    manifest = run / "manifest.json"
    m = json.loads(manifest.read_text())
    m["entries"] = [e for e in m["entries"] if e.get("command") != command]
    manifest.write_text(json.dumps(m))


def test_uges_run_keeps_a_mix_written_but_not_yet_recorded(tmp_path):
    """Interrupted between writing a mix and recording it in the manifest: the rerun keeps that
    mix (its own metadata shows it is this mix) and records it; a foreign dataset under the
    mix's name is still refused."""
    run = tmp_path / "run"
    uges("run", str(SMOKE), *RUN_SET, "--run-dir", str(run))
    mix = next((run / "datasets").glob("mix*"))
    before = (mix / "data" / "main_data.hdf5").read_bytes()
    _drop_manifest_entries(run, "mix")
    r = uges("run", str(SMOKE), *RUN_SET, "--run-dir", str(run))
    assert "skipped" in r.stderr
    entries = json.loads((run / "manifest.json").read_text())["entries"]
    assert any(e["command"] == "mix" and e["outputs"]["dataset"] == f"datasets/{mix.name}" for e in entries)
    assert (mix / "data" / "main_data.hdf5").read_bytes() == before  # kept as it was

    shutil.rmtree(mix)
    shutil.copytree(run / "datasets" / "soa-v0", mix)  # something else under the mix's name
    _drop_manifest_entries(run, "mix")
    r = uges("run", str(SMOKE), *RUN_SET, "--run-dir", str(run), check=False)
    assert r.returncode == 1 and "already exists" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
