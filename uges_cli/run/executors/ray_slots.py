"""Long-lived Ray actors that run a run's tasks one after another, warm: the Ray side of ``--executor ray``.

A fresh Ray worker process pays seconds for its first task (Python, torch and
torch's compiler stack, uges), and Ray starts and retires its task workers as
it sees fit. A :class:`Slot` actor instead imports all of that once, when it is
created (while the run's first dataset is made), holds what one task declares
(CPUs = its torch threads, one GPU when it trains on cuda) for its whole life,
and runs the tasks the driver hands it, one at a time, the way the ``--jobs``
pool keeps its worker processes.

A slot computes its tasks in a worker process of its own, the ``--jobs``
pool's (:mod:`.worker_process`), not in the actor's process. A threaded
actor's main thread wakes a hundred times a second and takes the GIL to look
for signals, and a cell computing in the actor's other thread took 4% and 14%
more CPU time than the same cell in a worker process (two sets of 10-12
alternating runs on a 2-core machine; a plain thread waking as often cost a
plain process 6%).

The driver's side is :class:`SlotPool`: it starts slots for the tasks that need
them (one kind of slot per resource shape), hands each task to an idle warm
slot of its shape, collects the slots' messages, and gives slots back to the
cluster when no task left needs their shape. A slot buffers the messages of
the task it runs and hands them over when the driver asks (it is a threaded
actor: ``drain`` answers while ``run`` relays), so the driver takes a task's
last messages after its outcome, in order, and nothing is lost.
"""

from __future__ import annotations

import importlib
import multiprocessing
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

from uges_cli.run.executors.cell import CellMessage, CellOutcome, worker_label
from uges_cli.run.executors.tasks import WARM_MODULES
from uges_cli.run.executors.worker_process import WorkerProcess

#: A task whose slot died (its process or node lost) is handed to a fresh slot this many times, resuming.
RETRIES_ON_WORKER_DEATH = 2
#: Slots of one shape that fail to start this many times in a row fail the tasks waiting for them.
START_FAILURES = 3
#: Seconds a task gets to unwind (remove its temporary files) when the run stops under it.
STOP_GRACE_S = 10.0

Shape = tuple[int, int]  # (CPUs, GPUs) a task declares


def shape_of(task: Any) -> Shape:
    """What ``task`` declares to Ray: its torch threads as CPUs, and its GPUs."""
    return int(task.threads), int(task.gpus)


class Slot:
    """One Ray actor (made with ``max_concurrency=2``) that runs tasks one after another in its worker process.

    ``run`` hands a task to the worker and relays its messages, in one of the
    actor's threads, while ``drain`` answers in the other. The worker (forked
    from the warm actor) is the ``--jobs`` pool's: every task sets its own
    torch threads and seeds what it draws from, so a warm slot gives the same
    bits as a fresh process. The worker inherits what Ray gave the actor (its
    GPU, its thread count) and exits when the actor does.
    """

    def __init__(self) -> None:
        t0 = time.perf_counter()
        for name in WARM_MODULES:  # what the first task would import (cells load torch's compiler)
            try:
                importlib.import_module(name)
            except Exception:
                pass
        # The actor is its workers' fork server: it has imported what tasks use and computes nothing
        # itself (torch starts no thread on import), so a fork of it starts warm, as the --jobs pool's
        # workers do, without a second process importing it all again. The worker never calls into
        # Ray (its threads are not in the fork) and leaves with os._exit, not through Ray's exit hooks.
        self._ctx = multiprocessing.get_context("fork")
        self._worker: WorkerProcess | None = self._fresh_worker()
        self.warm_s = time.perf_counter() - t0
        self._lock = threading.Lock()
        self._messages: list[CellMessage] = []
        self._ended = threading.Event()
        self._ended.set()

    def _fresh_worker(self) -> WorkerProcess:
        worker = WorkerProcess.start(self._ctx)
        worker.wait_ready()
        return worker

    def ready(self) -> tuple[str, float]:
        """Where the slot runs (``host pid N``) and the seconds its imports took: answered once it is warm."""
        return worker_label(), self.warm_s

    def run(self, task: Any) -> CellOutcome:
        """Run one task in the worker; its messages wait for :meth:`drain`."""
        self._ended.clear()
        try:
            worker = self._assign(task)
            while True:
                item = worker.receive()
                if worker.ended:  # it died (or was stopped) under the task: the next task gets a fresh one
                    self._worker = None
                    self._put(item.steps[-1])
                if isinstance(item, CellOutcome):
                    return item
                self._put(item)
        finally:
            self._ended.set()

    def _assign(self, task: Any) -> WorkerProcess:
        """Hand ``task`` to the worker; a fresh one if it died while idle (killed from outside)."""
        worker = self._worker
        if worker is not None and worker.proc.exitcode is None:
            try:
                worker.assign(task)
                return worker
            except OSError:  # it died just now
                pass
        if worker is not None:
            worker.close()
        worker = self._worker = self._fresh_worker()
        worker.assign(task)
        return worker

    def stop(self, timeout: float) -> bool:
        """Stop the running task, as Ctrl-C stops a ``--jobs`` worker's, and wait up to ``timeout`` s for it to unwind.

        The driver calls this when the run stops (Ctrl-C, or a dataset failed)
        before it ends the slot: the worker gets SIGTERM, removes its temporary
        files, keeps its last checkpoint and exits. True when no task is left running.
        """
        if self._ended.is_set():
            return True
        if self._worker is not None:
            self._worker.terminate()
        return self._ended.wait(timeout)

    def drain(self) -> list[CellMessage]:
        """The messages put since the last call, oldest first."""
        with self._lock:
            items, self._messages = self._messages, []
        return items

    def _put(self, msg: CellMessage) -> None:
        with self._lock:
            self._messages.append(msg)


@dataclass
class _Handle:
    """The driver's record of one slot."""

    actor: Any
    shape: Shape
    starting: Any  # the ``ready`` call's ref until the slot is warm, then None
    task: Any = None  # the task it runs
    running: Any = None  # the ``run`` call's ref while it runs one
    where: str = ""  # where it runs, once warm
    last_step: str = ""  # the step its task is in (for the message when the slot dies)


@dataclass
class SlotPool:
    """The driver's slots on one Ray instance or cluster (see the module docstring).

    Args:
        ray: the imported ``ray`` module (connected).
        local: the instance is this command's own (its size is all there is:
            slots are started up to what it holds, and a task it can never hold
            fails at once); on a cluster, slots are asked for as tasks need
            them, and Ray (or its autoscaler) places them.
        on_message: the driver's message handler (called in the driver's thread).
    """

    ray: Any
    local: bool
    on_message: Callable[[CellMessage], None]
    slots: list[_Handle] = field(default_factory=list)
    waiting: list[Any] = field(default_factory=list)  # taken from the graph, not yet on a slot (oldest first)
    attempts: Counter = field(default_factory=Counter)  # per task index: slots that died under it
    start_failures: Counter = field(default_factory=Counter)  # per shape, in a row
    warm_s: list[float] = field(default_factory=list)  # each warm slot's import time
    _totals: dict[str, float] | None = None

    # ----------------------------------------------------------------- slots

    def start(self, shape: Shape) -> None:
        """Ask Ray for one more slot of ``shape`` (it warms up in its own process)."""
        cpus, gpus = shape
        actor = self.ray.remote(Slot).options(
            num_cpus=cpus, num_gpus=gpus, max_concurrency=2, max_restarts=0,
            name=f"uges-slot-{uuid.uuid4().hex[:8]}").remote()
        self.slots.append(_Handle(actor, shape, actor.ready.remote()))

    def stop(self, slot: _Handle) -> None:
        """End a slot (its task, if any, dies with it) and forget it."""
        try:
            self.ray.kill(slot.actor, no_restart=True)
        except Exception:  # already gone
            pass
        if slot in self.slots:
            self.slots.remove(slot)

    def stop_all(self, grace: float = 0.0) -> None:
        """End every slot; with ``grace``, first interrupt their tasks and give them that long to unwind."""
        busy = [s for s in self.slots if s.task is not None]
        if grace and busy:
            try:
                self.ray.get([s.actor.stop.remote(grace) for s in busy], timeout=grace + 5)
            except Exception:  # a slot already gone, or slow to answer: it is ended below all the same
                pass
        for slot in list(self.slots):
            self.stop(slot)

    def totals(self) -> dict[str, float]:
        """The instance's CPUs and GPUs (read once for this command's own instance: it does not grow)."""
        if self._totals is None or not self.local:
            total = self.ray.cluster_resources()
            self._totals = {"CPU": float(total.get("CPU", 0)), "GPU": float(total.get("GPU", 0))}
        return dict(self._totals)

    def capacity(self) -> dict[str, float]:
        """The instance's CPUs and GPUs less what this pool's slots hold (asked for, warm or not)."""
        free = self.totals()
        for s in self.slots:
            free["CPU"] -= s.shape[0]
            free["GPU"] -= s.shape[1]
        return free

    @staticmethod
    def fits(shape: Shape, free: dict[str, float]) -> bool:
        return shape[0] <= free["CPU"] + 1e-9 and shape[1] <= free["GPU"] + 1e-9

    def size(self, need: Counter, want: Counter | None = None) -> None:
        """Start and stop slots: ``need`` per shape for the tasks waiting and running, ``want`` to warm up ahead.

        A shape short of what it needs gets slots first, if necessary in place of
        idle slots that no waiting or running task needs; then, in what is left,
        each shape gets up to ``want`` (default ``need``) slots, warming up for
        tasks to come, one after another (a slot's imports take a core for
        seconds: on a small machine, several at once would slow the task that
        runs in the driver, the start of the run's longest chain); idle slots
        beyond what their shape wants are given back.
        On a cluster a needed shape gets at least one slot whatever the current
        free resources (an autoscaler adds nodes for what is asked).
        """
        want = need if want is None else want
        for slot in self._idle():
            if self._count(slot.shape) > max(want[slot.shape], need[slot.shape]):
                self.stop(slot)
        for shape, n in need.items():
            self._grow(shape, n, make_room=lambda: self._free_one(need))
        for shape, n in want.items():
            if any(s.starting is not None for s in self.slots):
                return  # ahead of need, one slot warms up at a time: its imports compete with the work running
            self._grow(shape, min(n, self._count(shape) + 1), make_room=lambda: False)

    def _grow(self, shape: Shape, n: int, make_room: Callable[[], bool]) -> None:
        """Start slots of ``shape`` up to ``n`` while they fit (``make_room`` frees resources when it can)."""
        while self._count(shape) < n:
            if not (self.fits(shape, self.capacity()) or (not self.local and self._count(shape) == 0)):
                if make_room():
                    continue
                return
            self.start(shape)

    def _free_one(self, need: Counter) -> bool:
        """Give back one idle slot that no waiting or running task needs; False when there is none."""
        for slot in self._idle():
            if self._count(slot.shape) > need[slot.shape]:
                self.stop(slot)
                return True
        return False

    def _idle(self) -> list[_Handle]:
        """Slots without a task, those still warming up first (cheapest to give back)."""
        return sorted((s for s in self.slots if s.task is None), key=lambda s: s.starting is None)

    def _count(self, shape: Shape) -> int:
        return sum(s.shape == shape for s in self.slots)

    def never_fits(self, shape: Shape) -> str | None:
        """On this command's own instance: why a task of ``shape`` can never start there (None if it can)."""
        if not self.local:
            return None  # a cluster may grow (an autoscaler adds nodes for what is asked)
        total = self.totals()
        if self.fits(shape, total):
            return None
        return (f"it needs {shape[0]} CPU(s) and {shape[1]} GPU(s), and the local Ray instance has "
                f"{total['CPU']:g} CPU(s) and {total['GPU']:g} GPU(s)")

    # ----------------------------------------------------------------- tasks

    def assign(self) -> None:
        """Hand waiting tasks, oldest first, to idle warm slots of their shape."""
        for task in list(self.waiting):
            slot = self.warm_idle(shape_of(task))
            if slot is None:
                continue
            self.waiting.remove(task)
            slot.task, slot.last_step = task, getattr(task, "kind", "train")
            slot.running = slot.actor.run.remote(task)

    def warm_idle(self, shape: Shape) -> _Handle | None:
        """A slot of ``shape`` that is warm and has no task, if there is one."""
        return next((s for s in self.slots if s.starting is None and s.task is None and s.shape == shape), None)

    def busy(self) -> int:
        return sum(s.task is not None for s in self.slots)

    def refs(self) -> list[Any]:
        """What the driver waits on: slots warming up and tasks running."""
        return [s.starting for s in self.slots if s.starting is not None] + \
               [s.running for s in self.slots if s.running is not None]

    def drain(self) -> None:
        """Pass on the messages of every running task (one round trip for all slots)."""
        running = [s for s in self.slots if s.task is not None]
        if not running:
            return
        refs = [s.actor.drain.remote() for s in running]
        try:
            answers = self.ray.get(refs, timeout=60)
        except self.ray.exceptions.RayError:  # a slot died: its run call says so (see collect); the others answer
            answers = [self._answer(ref) for ref in refs]
        for slot, messages in zip(running, answers):
            self._pass_on(slot, messages)

    def _answer(self, ref: Any) -> list[CellMessage]:
        try:
            return self.ray.get(ref, timeout=60)
        except self.ray.exceptions.RayError:
            return []

    def _pass_on(self, slot: _Handle, messages: list[CellMessage]) -> None:
        for msg in messages:
            if msg.kind == "step":
                slot.last_step = msg.step
            self.on_message(msg)

    def collect(self, ready: list[Any], finish: Callable[[int, CellOutcome], None]) -> None:
        """Deal with refs that ``ray.wait`` found ready: warm slots, ended tasks, dead slots."""
        exc_type = self.ray.exceptions.RayError
        for slot in list(self.slots):
            if slot.starting is not None and slot.starting in ready:
                try:
                    slot.where, warm = self.ray.get(slot.starting)
                    slot.starting = None
                    self.warm_s.append(warm)
                    self.start_failures[slot.shape] = 0
                except exc_type as exc:  # it could not start (a node without uges, a node lost)
                    self.stop(slot)
                    self._start_failed(slot.shape, exc, finish)
            elif slot.running is not None and slot.running in ready:
                task = slot.task
                try:
                    out = self.ray.get(slot.running)
                    self._pass_on(slot, self.ray.get(slot.actor.drain.remote(), timeout=60))  # its last messages
                except exc_type as exc:  # the slot's process or node died under the task
                    self.stop(slot)
                    self._died(task, slot.last_step, exc, finish)
                    continue
                slot.task = slot.running = None
                finish(task.index, out)

    def _died(self, task: Any, step: str, exc: BaseException, finish: Callable[[int, CellOutcome], None]) -> None:
        self.attempts[task.index] += 1
        if self.attempts[task.index] <= RETRIES_ON_WORKER_DEATH:
            self.waiting.insert(0, task)  # a fresh slot resumes it from its last checkpoint
            return
        error = f"the Ray worker running it died ({ray_error(exc)}); rerun to resume it"
        self.fail(task, step, error, finish)

    def _start_failed(self, shape: Shape, exc: BaseException, finish: Callable[[int, CellOutcome], None]) -> None:
        self.start_failures[shape] += 1
        if self.start_failures[shape] < START_FAILURES:
            return
        self.start_failures[shape] = 0
        for task in [t for t in self.waiting if shape_of(t) == shape]:
            self.waiting.remove(task)
            self.fail(task, getattr(task, "kind", "train"), f"no Ray worker could start for it ({ray_error(exc)})",
                      finish)

    def fail(self, task: Any, step: str, error: str, finish: Callable[[int, CellOutcome], None]) -> None:
        """Report ``task`` as failed at ``step`` with ``error`` (the others go on)."""
        msg = CellMessage(task.index, "step", step, "failed", error)
        self.on_message(msg)
        finish(task.index, CellOutcome(task.index, error, step, [msg]))


def ray_error(exc: BaseException) -> str:
    """A Ray exception's first line, with its type."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


__all__ = ["Slot", "SlotPool", "shape_of", "ray_error", "RETRIES_ON_WORKER_DEATH"]
