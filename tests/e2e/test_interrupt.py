"""Ctrl-C stops ``uges run --jobs 2`` (and ``--executor ray``) promptly, cleanly, and the rerun finishes.

A terminal's Ctrl-C sends SIGINT to the whole foreground process group: the
command, its fork server and its workers. Each test starts ``uges run`` in a
session of its own, waits for a marker of real work, sends SIGINT to that
group (as the terminal does), and checks that the command exits with 130 and
the one-line "interrupted; resume with" message (no traceback, no crash at
exit), that no process of the group is left, and that nothing half-written
is left in the run directory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
UGES = [sys.executable, "-m", "uges_cli.cli"]
#: Seconds the command may take to stop after Ctrl-C: seconds when quiet; generous, as CI shares its machine.
STOP_S = 180


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", COLUMNS="200", RAY_USAGE_STATS_ENABLED="0")
    env.pop("MINARI_DATASETS_PATH", None)
    return env


def _interrupted(args: list[str], marker, within: float = 300) -> tuple[int, str, float]:
    """Start ``uges ARGS`` in its own session, SIGINT its group once ``marker()`` holds.

    Returns the exit code, the output, and the seconds from SIGINT to exit; asserts
    that no process of the group outlives the command for long.
    """
    # SIGINT as a terminal's foreground job has it: a test run started in the background by a
    # script inherits SIGINT ignored (POSIX shells do that), and so would the command.
    proc = subprocess.Popen([*UGES, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env(), start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + within
        while not marker():
            assert proc.poll() is None, f"uges ended before the marker: {proc.communicate()[0][-3000:]}"
            assert time.monotonic() < deadline, "the marker never appeared"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        t0 = time.monotonic()
        out, _ = proc.communicate(timeout=STOP_S)
        stopped = time.monotonic() - t0
        deadline = time.monotonic() + 120  # the fork server (and Ray's processes) exit once the command has gone
        while _group_alive(proc.pid):
            assert time.monotonic() < deadline, "a process of the command's group outlived it"
            time.sleep(0.2)
        return proc.returncode, out, stopped
    finally:
        if _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _assert_clean_stop(code: int, out: str, run: Path) -> None:
    assert code == 130, out[-3000:]
    assert "Traceback" not in out and "Fatal Python error" not in out, out[-3000:]
    lines = [line for line in out.splitlines() if line.strip()]
    assert lines[-1].startswith("error: interrupted; resume with: uges run "), lines[-3:]
    assert f"--run-dir {run}" in lines[-1]
    left = [p for p in run.rglob("*") if p.name.endswith((".tmp", ".old")) or ".tmp" in p.name]
    assert not left, left


@pytest.mark.parametrize("executor", [["--jobs", "2"], ["--executor", "ray", "--jobs", "2"]], ids=["pool", "ray"])
def test_ctrl_c_mid_training_stops_every_cell_and_the_rerun_finishes(tmp_path, executor):
    if "ray" in executor:
        pytest.importorskip("ray")
    run = tmp_path / "run"
    args = ["run", str(SMOKE), "--run-dir", str(run), *executor,
            "--set", "train.steps=600", "--set", "train.checkpoint_every=20"]
    code, out, _ = _interrupted(args, lambda: any(run.glob("train/*/last.pt")))
    _assert_clean_stop(code, out, run)  # the cells on workers or Ray tasks removed their temporary files too
    assert not (run / "report").exists()
    if "ray" in executor:
        return  # the rerun is the same on either executor: once is enough for the suite

    r = subprocess.run([*UGES, *args], capture_output=True, text=True, env=_env(), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    text = r.stdout + r.stderr
    assert "resumed from step" in text or "skipped" in text, text[-3000:]  # it went on from what was there
    assert (run / "report").is_dir()


def test_ctrl_c_while_a_worker_makes_a_dataset(tmp_path):
    # The two collections run side by side in the pool; the first is long: once the second is
    # written, Ctrl-C lands while a worker is in the middle of the first.
    run = tmp_path / "run"
    args = ["run", str(SMOKE), "--run-dir", str(run), "--jobs", "2", "--set", "collect.soa.successful=1000"]
    code, out, _ = _interrupted(args, lambda: (run / "datasets" / "expert-v0" / "data" / "metadata.json").exists())
    _assert_clean_stop(code, out, run)
    assert "collect soa: done" not in out
    assert not (run / "datasets" / "soa-v0").exists()  # the interrupted collection left nothing behind
