"""The private local Ray instance: the processes it runs, its size, and nothing left after stop()."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from uges_cli.commands.executors.ray_local import LocalInstance  # noqa: E402


def _alive(pid: int) -> bool:
    """Whether a process runs (a zombie, ended but not yet reaped, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] not in "ZX"


def _wait_gone(pids: list[int], seconds: float = 15.0) -> list[int]:
    deadline = time.monotonic() + seconds
    while (left := [p for p in pids if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.fixture
def fresh():
    if ray.is_initialized():
        ray.shutdown()
    yield
    if ray.is_initialized():
        ray.shutdown()


def test_the_instance_runs_without_the_monitors_and_stop_ends_its_processes(fresh):
    from ray._private import ray_constants

    instance = LocalInstance(ray, 1)
    instance.start()
    try:
        assert ray.is_initialized()
        assert ray.cluster_resources().get("CPU") == 1
        kinds = set(instance.node.all_processes)
        assert ray_constants.PROCESS_TYPE_GCS_SERVER in kinds and ray_constants.PROCESS_TYPE_RAYLET in kinds
        assert ray_constants.PROCESS_TYPE_MONITOR not in kinds
        assert ray_constants.PROCESS_TYPE_LOG_MONITOR not in kinds
        assert ray.get(ray.remote(lambda x: x + 1).remote(41)) == 42  # it runs tasks
        pids = [info.process.pid for infos in instance.node.all_processes.values() for info in infos]
    finally:
        instance.stop()
    assert not ray.is_initialized()
    assert _wait_gone(pids) == []


def test_where_the_node_class_cannot_be_used_ray_init_starts_the_instance(fresh, monkeypatch):
    monkeypatch.setattr(LocalInstance, "_start_node", lambda self: None)
    instance = LocalInstance(ray, 1)
    instance.start()
    try:
        assert instance.node is None
        assert ray.cluster_resources().get("CPU") == 1
    finally:
        instance.stop()
    assert not ray.is_initialized()
