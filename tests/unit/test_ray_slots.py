"""The Ray executor's slots, on a stand-in for Ray that runs every call at once, in this process.

What is checked here is the driver's bookkeeping, which a 2-CPU machine cannot
show with real Ray: each slot declares its tasks' CPUs and GPUs, a task a local
instance can never hold fails with one line while the others run, a slot that
dies under a task hands it to a fresh slot (and, after the retries, fails it
alone), slots of a shape nothing needs any more are given back, and a task's
messages reach the driver in order, before its outcome.
"""

from __future__ import annotations

import types
from dataclasses import dataclass

from uges_cli.run.executors.cell import CellMessage, CellOutcome
from uges_cli.run.executors.ray_backend import RayExecutor
from uges_cli.run.executors.ray_slots import RETRIES_ON_WORKER_DEATH
from uges_cli.run.graph import TaskGraph


class FakeRayError(Exception):
    pass


class Ref:
    """A finished call: its value, or the error ``ray.get`` raises."""

    def __init__(self, fn, *args):
        try:
            self.value, self.error = fn(*args), None
        except FakeRayError as exc:
            self.value, self.error = None, exc


class FakeSlot:
    """Stands in for :class:`ray_slots.Slot`: runs a fake task, or dies under it (``task.dies`` times)."""

    deaths: dict[int, int] = {}

    def __init__(self):
        self.messages = []
        self.alive = True

    def ready(self):
        return "fake pid 1", 0.0

    def run(self, task):
        if FakeSlot.deaths.get(task.index, 0) < task.dies:
            FakeSlot.deaths[task.index] = FakeSlot.deaths.get(task.index, 0) + 1
            self.alive = False
            raise FakeRayError("the actor died unexpectedly")
        for status in ("start", "done"):
            self.messages.append(CellMessage(task.index, "step", "train", status))
        return CellOutcome(task.index)

    def drain(self):
        out, self.messages = self.messages, []
        return out


class Method:
    def __init__(self, instance, name):
        self.instance, self.name = instance, name

    def remote(self, *args):
        if not self.instance.alive:  # every call to a dead actor fails, as in Ray
            return Ref(_dead)
        return Ref(getattr(self.instance, self.name), *args)


def _dead(*args):
    raise FakeRayError("the actor is dead")


class Actor:
    def __init__(self, ray, options):
        self.options, self.instance, self.killed = options, FakeSlot(), False
        ray.actors.append(self)

    def __getattr__(self, name):
        return Method(self.instance, name)


class FakeRay:
    """What :class:`SlotPool` and :class:`RayExecutor` call on ``ray``."""

    def __init__(self, resources):
        self.resources = resources
        self.actors: list[Actor] = []
        self.exceptions = types.SimpleNamespace(RayError=FakeRayError)

    def remote(self, cls):
        ray = self

        class Factory:
            def options(self, **kw):
                return types.SimpleNamespace(remote=lambda: Actor(ray, kw))

        return Factory()

    def get(self, ref, timeout=None):
        if isinstance(ref, list):
            return [self.get(r) for r in ref]
        if ref.error is not None:
            raise ref.error
        return ref.value

    def wait(self, refs, num_returns=1, timeout=None):
        return list(refs), []

    def kill(self, actor, no_restart=True):
        actor.killed = True

    def cluster_resources(self):
        return dict(self.resources)


@dataclass
class Task:
    index: int
    threads: int = 1
    gpus: int = 0
    dies: int = 0  # times its slot dies under it

    @property
    def name(self):
        return f"task{self.index}"


def _run(tasks, resources, local=True, jobs=2):
    FakeSlot.deaths = {}
    ray = FakeRay(resources)
    ex = RayExecutor(jobs, 1)
    ex.ray, ex._local = ray, local
    graph = TaskGraph(tasks, {}, {}, blocked=lambda t, why: CellOutcome(t.index, why))
    messages = []
    ex._run(graph, messages.append, None)
    return graph, ray, messages


def test_a_task_the_local_instance_cannot_hold_fails_alone():
    graph, ray, _ = _run([Task(0), Task(1, gpus=1), Task(2), Task(3)], {"CPU": 2})
    assert graph.done and all(graph.outcomes[i].ok for i in (0, 2, 3))
    error = graph.outcomes[1].error
    assert error == ("task1 cannot run on Ray: it needs 1 CPU(s) and 1 GPU(s), and the local Ray "
                     "instance has 2 CPU(s) and 0 GPU(s)")
    assert ray.actors and len(ray.actors) <= 2  # warm slots are reused, never more than the instance holds
    assert all(a.options["num_cpus"] == 1 and a.options["num_gpus"] == 0 for a in ray.actors)
    assert all(a.killed for a in ray.actors)  # given back at the end


def test_slots_declare_each_tasks_cpus_and_gpus_on_a_cluster():
    tasks = [Task(0, threads=2), Task(1, threads=2), Task(2, threads=2, gpus=1), Task(3, threads=2, gpus=1)]
    graph, ray, _ = _run(tasks, {"CPU": 8, "GPU": 1}, local=False)
    assert all(o.ok for o in graph.outcomes.values())
    shapes = {(a.options["num_cpus"], a.options["num_gpus"]) for a in ray.actors}
    assert shapes == {(2, 0), (2, 1)}
    assert sum(a.options["num_gpus"] for a in ray.actors) == 1  # the cluster holds one GPU slot at a time
    assert all(a.options["max_concurrency"] == 2 for a in ray.actors)


def test_a_slot_that_dies_hands_its_task_to_a_fresh_one_then_fails_it_alone():
    survives = Task(0, dies=RETRIES_ON_WORKER_DEATH)
    lost = Task(1, dies=RETRIES_ON_WORKER_DEATH + 1)
    graph, ray, messages = _run([survives, lost, Task(2)], {"CPU": 2})
    assert graph.outcomes[0].ok and graph.outcomes[2].ok
    assert graph.outcomes[1].error.startswith("the Ray worker running it died (FakeRayError: the actor died")
    assert CellMessage(1, "step", "train", "failed", graph.outcomes[1].error) in messages
    assert sum(not a.instance.alive for a in ray.actors) == 2 * RETRIES_ON_WORKER_DEATH + 1


def test_messages_come_in_order_before_the_outcome():
    seen = []
    FakeSlot.deaths = {}
    ray = FakeRay({"CPU": 2})
    ex = RayExecutor(2, 1)
    ex.ray, ex._local = ray, True
    graph = TaskGraph([Task(0), Task(1)], {1: [0]}, {}, blocked=lambda t, why: CellOutcome(t.index, why))
    finish = graph.finish

    def recording_finish(index, outcome):
        seen.append(("outcome", index))
        finish(index, outcome)

    graph.finish = recording_finish
    ex._run(graph, lambda m: seen.append((m.status, m.cell)), None)
    assert seen == [("start", 0), ("done", 0), ("outcome", 0), ("start", 1), ("done", 1), ("outcome", 1)]


def test_a_ready_dataset_runs_in_the_driver_while_no_slot_is_warm_for_it(monkeypatch):
    from uges_cli.run.executors import ray_backend
    from uges_cli.run.executors.ray_slots import SlotPool, _Handle
    from uges_cli.run.executors.tasks import DatasetTask

    started = []
    monkeypatch.setattr(ray_backend.HeadStart, "start", classmethod(lambda cls, task: started.append(task) or task))
    cell = types.SimpleNamespace(index=5, threads=1, gpus=0)  # a cell: always on Ray
    mix = DatasetTask(index=2, run_path="/run", kind="mix", label="mix", config=types.SimpleNamespace(name="m"),
                      threads=1)
    pool = SlotPool(ray=None, local=True, on_message=lambda m: None)
    pool.waiting = [cell, mix]
    pool.slots = [_Handle(actor=None, shape=(1, 0), starting="warming")]
    assert RayExecutor._head_while_cold(pool) is mix  # the slot is still warming: the driver makes the mix
    assert pool.waiting == [cell] and started == [mix]

    pool.waiting = [mix]
    pool.slots[0].starting = None  # warm and idle: the mix goes to it
    assert RayExecutor._head_while_cold(pool) is None and pool.waiting == [mix]
    pool.slots[0].task = cell  # warm but busy
    assert RayExecutor._head_while_cold(pool) is mix
