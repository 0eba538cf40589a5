"""The private local Ray instance: the processes it runs, its size, and nothing left after stop().

Each check runs in a fresh Python process: a process that has run Ray sessions
can crash in a child it forks later (other tests here fork), so this file adds
no Ray session to the test process.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("ray")

_CHECK = textwrap.dedent('''
    import json, os, sys, time
    from pathlib import Path
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    import ray
    from ray._private import ray_constants
    from uges_cli.run.executors.ray_local import LocalInstance

    def alive(pid):  # a zombie (ended, not yet reaped) does not count
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return False
        return stat[stat.rindex(")") + 2] not in "ZX"

    if sys.argv[1] == "fallback":
        LocalInstance._start_node = lambda self: None
    instance = LocalInstance(ray, 1)
    instance.start()
    out = {"initialized": ray.is_initialized(), "cpus": ray.cluster_resources().get("CPU"),
           "task": ray.get(ray.remote(lambda x: x + 1).remote(41)), "node": instance.node is not None}
    pids = []
    if instance.node is not None:
        kinds = set(instance.node.all_processes)
        out["kinds"] = {"gcs": ray_constants.PROCESS_TYPE_GCS_SERVER in kinds,
                        "raylet": ray_constants.PROCESS_TYPE_RAYLET in kinds,
                        "monitor": ray_constants.PROCESS_TYPE_MONITOR in kinds,
                        "log_monitor": ray_constants.PROCESS_TYPE_LOG_MONITOR in kinds}
        pids = [info.process.pid for infos in instance.node.all_processes.values() for info in infos]
    instance.stop()
    out["after_stop_initialized"] = ray.is_initialized()
    deadline = time.monotonic() + 15
    while (left := [p for p in pids if alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    out["left"] = left
    print(json.dumps(out))
''')


def _check(mode: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHECK, mode], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_the_instance_runs_without_the_monitors_and_stop_ends_its_processes():
    out = _check("node")
    assert out["node"] and out["initialized"] and out["cpus"] == 1 and out["task"] == 42
    assert out["kinds"] == {"gcs": True, "raylet": True, "monitor": False, "log_monitor": False}
    assert not out["after_stop_initialized"]
    assert out["left"] == []


def test_where_the_node_class_cannot_be_used_ray_init_starts_the_instance():
    out = _check("fallback")
    assert not out["node"] and out["initialized"] and out["cpus"] == 1 and out["task"] == 42
    assert not out["after_stop_initialized"]
