"""The order of a recipe's steps: every task after what it reads, the longest chains first.

A ``ratio`` cell with ``expert_ratio = "match:<sampler>"`` and a ``shuffled`` or
``schedule`` cell (matched to ``train.match``, UGES by default) read the decisions log of
another cell of the grid: the same dataset and seed, that sampler; every cell
reads its dataset, and every mix reads the collections it draws from.
:func:`waves` checks those matches when a recipe is loaded. :class:`TaskGraph`
hands the tasks of a run to an executor one at a time, each as soon as what it
reads is complete (not wave by wave, so a worker never waits for a whole wave
to end), and among the ready ones the task with the longest chain of work
behind it first (the critical path: a UGES run before the naive run of the
same seed, because its controls wait for it). A task whose input failed is
not started: it fails with a line naming that input (a rerun makes both).

With a ``grouping`` (``uges run --fuse N``), a ready task with a group key comes
out together with other ready tasks of the same key, as one group (cells trained
as one batched ensemble, :mod:`uges_cli.algos.cql_group` and
:mod:`uges_cli.algos.cql_sac_group`): the highest-priority ones, at most N (or
the kind's own limit, ``Grouping.limit``), in groups of equal size over the
executor's slots, so that two workers get two halves rather than one a full
group and the other the rest. The graph records each member's outcome as if it had run alone.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, replace
from typing import Any, Callable, Hashable, Sequence

from uges_cli.errors import UsageError
from uges_cli.sampling.setup import matched_target


def matched_sampler(cfg: Any) -> str | None:
    """The sampler whose run of the same dataset and seed ``cfg`` reads, or None (one home for
    which controls read which run: :func:`uges_cli.sampling.setup.matched_target`)."""
    return matched_target(cfg)


def matched_run(cfg: Any) -> str | None:
    """The name of the training run ``cfg`` reads (same dataset and seed), or None."""
    target = matched_sampler(cfg)
    return None if target is None else cfg.sibling_run_name(target, cfg.dataset)  # the one name train reads too


def waves(configs: Sequence[Any]) -> list[list[int]]:
    """The grid's cell indices in waves: no cell reads a cell of its own or a later wave.

    Raises:
        UsageError: a cell is matched to a run the grid does not train, or the
            matches go round in a circle.
    """
    index = {cfg.run_name(cfg.dataset): i for i, cfg in enumerate(configs)}
    depth: dict[int, int] = {}

    def level(i: int, seen: tuple[int, ...] = ()) -> int:
        if i in depth:
            return depth[i]
        if i in seen:
            raise UsageError("the recipe's matched controls are matched to each other in a circle")
        cfg = configs[i]
        target = matched_run(cfg)
        if target is None:
            depth[i] = 0
        elif target not in index:
            raise UsageError(f"train: {cfg.run_name(cfg.dataset)} (sampler {cfg.sampler}) is matched to the "
                             f"{matched_sampler(cfg)} run {target}, which the recipe does not train: add "
                             f"{matched_sampler(cfg)!r} to train.samplers")
        else:
            depth[i] = level(index[target], seen + (i,)) + 1
        return depth[i]

    for i in range(len(configs)):
        level(i)
    return [[i for i in range(len(configs)) if depth[i] == d] for d in range(max(depth.values(), default=-1) + 1)]


@dataclass(frozen=True)
class Grouping:
    """How ready tasks are handed out together.

    Attributes:
        key: a task's group key (tasks of one key may run as a group), None for a task that runs alone.
        make: builds the group task from its members (highest priority first); the group's
            ``.index`` is its first member's.
        size: the most tasks in a group (1: no groups).
        slots: tasks the executor runs at a time (the ready ones are split over them).
        limit: optionally, the most tasks in a group of this task's kind (below ``size``
            where larger groups of that kind are measured to be slower).
    """

    key: Callable[[Any], Hashable | None]
    make: Callable[[list[Any]], Any]
    size: int
    slots: int = 1
    limit: Callable[[Any], int] | None = None


class TaskGraph:
    """The tasks of one run, with what each reads, handed out in priority order as they become ready.

    Args:
        tasks: objects with a unique ``.index`` and a ``.name``.
        deps: ``index -> indices`` of the tasks it reads (each must be in ``tasks``).
        cost: ``index -> work`` (any unit, e.g. training steps); the priority of a
            task is its cost plus the largest priority among the tasks that read it.
        blocked: ``(task, why) -> outcome`` for a task not started because a task
            it reads failed; the outcome is recorded like a finished one.
        in_order: hand out the ready tasks by index instead (the serial run keeps
            the recipe's order).
        fatal: tasks whose failure stops the run (the datasets): then nothing more
            is handed out and nothing is blocked.
        grouping: hand out ready tasks of one key together (see the module docstring).
    """

    def __init__(self, tasks: Sequence[Any], deps: dict[int, list[int]], cost: dict[int, float],
                 blocked: Callable[[Any, str], Any], in_order: bool = False, fatal: Sequence[int] = (),
                 grouping: Grouping | None = None):
        self.tasks = {t.index: t for t in tasks}
        self.deps = {i: sorted(set(deps.get(i, ()))) for i in self.tasks}
        self.readers: dict[int, list[int]] = {i: [] for i in self.tasks}
        for i, ds in self.deps.items():
            for d in ds:
                self.readers[d].append(i)
        self._blocked = blocked
        self._fatal = set(fatal)
        self.outcomes: dict[int, Any] = {}
        self.running: set[int] = set()
        self.stopped = False
        self._waiting_on = {i: len(ds) for i, ds in self.deps.items()}
        prio: dict[int, float] = {}
        for i in self._reverse_topological():
            prio[i] = cost.get(i, 0.0) + max((prio[r] for r in self.readers[i]), default=0.0)
        self._key = {i: (i,) if in_order else (-prio[i], i) for i in self.tasks}
        self._ready = [self._key[i] for i, n in self._waiting_on.items() if n == 0]
        heapq.heapify(self._ready)
        self._grouping = grouping if grouping is not None and grouping.size > 1 else None
        self._groups: dict[int, list[Any]] = {}  # a group's index -> its members, while it runs
        self._planned: dict[Hashable, int] = {}  # a key's group size for the cells ready together

    def _reverse_topological(self) -> list[int]:
        order, seen = [], set()

        def visit(i: int) -> None:  # depth first over the readers: a task after everything that reads it
            if i in seen:
                return
            seen.add(i)
            for r in self.readers[i]:
                visit(r)
            order.append(i)

        for i in sorted(self.tasks):
            visit(i)
        return order

    @property
    def done(self) -> bool:
        """Nothing left to hand out or to wait for (or :meth:`stop` was called and nothing runs)."""
        if self.stopped:
            return not self.running
        return len(self.outcomes) == len(self.tasks)

    def peek_ready(self) -> Any | None:
        """The task :meth:`next_ready` would hand out next, left in place (None when none is ready)."""
        while self._ready and not self.stopped:
            i = self._ready[0][-1]
            if i not in self.outcomes:
                return self.tasks[i]
            heapq.heappop(self._ready)
        return None

    def next_ready(self) -> Any | None:
        """The ready task of highest priority (now counted as running), or None when none is ready.

        With a grouping, a group of ready tasks of that task's key instead (see the module docstring).
        """
        while self._ready and not self.stopped:
            i = heapq.heappop(self._ready)[-1]
            if i in self.outcomes:  # finished without a worker (complete on disk) after it became ready
                continue
            self.running.add(i)
            key = self._grouping.key(self.tasks[i]) if self._grouping is not None else None
            return self.tasks[i] if key is None else self._group_with(i, key)
        return None

    def _group_with(self, first: int, key: Hashable) -> Any:
        g = self._grouping
        same = sorted(k for k in self._ready if k[-1] not in self.outcomes and g.key(self.tasks[k[-1]]) == key)
        # The ready cells in equal groups: as few rounds of `slots` groups as `size` allows, then the
        # cells spread evenly over them (20 cells, 2 slots, size 8: 4 groups of 5, not 8, 8, 2, 2).
        # The size is planned once for the cells ready together and kept until they are handed out.
        n, slots = len(same) + 1, max(1, g.slots)
        most = min(g.size, g.limit(self.tasks[first])) if g.limit is not None else g.size
        rounds = math.ceil(n / (slots * most))
        size = self._planned.get(key) or min(most, math.ceil(n / (slots * rounds)))
        if n > size:
            self._planned[key] = size
        else:
            self._planned.pop(key, None)
        if size <= 1:
            return self.tasks[first]
        taken = {k[-1] for k in same[:size - 1]}
        self._ready = [k for k in self._ready if k[-1] not in taken]
        heapq.heapify(self._ready)
        members = [self.tasks[first]] + [self.tasks[k[-1]] for k in same[:size - 1]]
        self.running.update(taken)
        self._groups[first] = members
        return g.make(members)

    def finish(self, index: int, outcome: Any) -> None:
        """Record a handed-out task's outcome (``.ok``); readers become ready, or blocked when it failed.

        For a group (``index`` its first member's): a list of its members' outcomes, or one
        outcome that every member shares (its worker died).
        """
        members = self._groups.pop(index, None)
        if members is None:
            self._finish_one(index, outcome)
            return
        outcomes = outcome if isinstance(outcome, list) else [replace(outcome, cell=m.index) for m in members]
        for member, out in zip(members, outcomes):
            self._finish_one(member.index, out)

    def _finish_one(self, index: int, outcome: Any) -> None:
        self.running.discard(index)
        self.outcomes[index] = outcome
        if not outcome.ok and index in self._fatal:
            self.stop()
            return
        failed = [] if outcome.ok else [(index, self.tasks[index].name)]
        for r in self.readers[index]:
            self._waiting_on[r] -= 1
        for r in self.readers[index]:
            if failed:
                self._block(r, failed[0][1])
            elif self._waiting_on[r] == 0 and r not in self.outcomes:
                heapq.heappush(self._ready, self._key[r])
                self._planned.clear()  # newly ready cells: the next group plans again

    def _block(self, index: int, failed_name: str) -> None:
        if index in self.outcomes:
            return
        task = self.tasks[index]
        self.outcomes[index] = self._blocked(task, failed_name)
        for r in self.readers[index]:
            self._block(r, task.name)

    def stop(self) -> None:
        """Hand out nothing more (a dataset failed: the run stops)."""
        self.stopped = True
