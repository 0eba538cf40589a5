"""The online trainer: one env-step loop for every agent uges trains online (QR-DQN SOA, SAC).

A learner plugs in by subclassing :class:`OnlineTrainer` and giving

* ``explore(obs)``: the action to take now (its exploration rule: epsilon-greedy,
  random start steps, sampled actions), drawn from ``self.rng`` or the learner;
* ``self.learner``: an object with ``update(batch) -> metrics``, ``num_updates``
  and ``state_dict()`` (``DiscreteCQLLearner``, ``CQLSACLearner``);
* ``train_record(metrics)``: its fields of the periodic ``train`` metrics line;
* ``after_step()``: evaluations, snapshots and band selection; a non-None return
  ends training with that result;
* ``save()``: its resumable training state, where it has one: written every
  ``checkpoint_every`` env steps, on Ctrl-C and at the end; or, with
  ``checkpoint_at_episode_end``, only at the first episode end after each
  multiple of ``checkpoint_every`` (between episodes the env holds nothing
  that its next seeded reset does not recreate, so a resume from there is
  exact; Ctrl-C then keeps the last such save).

The loop owns what they share: the env and its seeded episodes, the replay
buffer and its update schedule, step and episode counters, wall time, the
``metrics.jsonl`` log (:func:`trim_metrics` cuts it back to a resumed state)
and the progress callback. The band rule both agents use to pick a snapshot is
:func:`first_confirmed`.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TypeVar

import gymnasium as gym
import numpy as np
import torch

from uges_cli.agents.replay import ReplayBuffer
from uges_cli.errors import UgesError
from uges_cli.rollout.core import episode_seed
from uges_cli.storage.textfiles import keep_jsonl_records

C = TypeVar("C")
METRICS_FILE = "metrics.jsonl"


class OnlineTrainer:
    """The shared loop; see the module docstring for what a subclass adds.

    Attributes set by the subclass before :meth:`run`: ``learner``, ``buffer``,
    ``rng``, ``batch_size``, ``learning_starts`` (env steps of the current
    attempt before updates start), ``update_every``, ``log_every``,
    ``checkpoint_every`` (None: no periodic save), ``budget`` (env steps) and
    ``episode_base`` (episode ``i`` resets with ``episode_seed(episode_base, i)``).
    """

    learner: Any
    buffer: ReplayBuffer
    rng: np.random.Generator
    batch_size: int
    learning_starts: int
    update_every: int = 1
    log_every: int
    checkpoint_every: int | None = None
    checkpoint_at_episode_end: bool = False
    budget: int
    episode_base: int

    def __init__(self, env: gym.Env, folder: Path, on_progress: Callable[[dict], None] | None):
        self.env = env
        self.dir = folder
        self.on_progress = on_progress
        self.step = 0  # env steps so far (all attempts)
        self.episode = 0  # training episodes so far
        self.attempt_start = 0  # env step at which the current attempt began (a fresh start resets it)
        self.seconds = 0.0  # wall time of training, summed over resumes
        self.last_return: float | None = None  # return of the last finished training episode
        self.history: list[dict] = []
        self._t_start = time.perf_counter()

    # ---- what a learner adds
    def explore(self, obs: Any) -> Any:
        raise NotImplementedError

    def train_record(self, metrics: dict[str, float]) -> dict[str, Any]:
        raise NotImplementedError

    def after_step(self) -> Any:
        return None

    def save(self) -> None:
        pass

    def restore(self, state: dict) -> None:
        """Continue from what :meth:`save` wrote (where a learner saves anything)."""
        raise NotImplementedError

    def resume_from(self, state: dict, path: Path, what: str) -> None:
        """:meth:`restore`, or a one-line error naming ``path`` when the state does not fit this trainer."""
        try:
            self.restore(state)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
            raise UgesError(f"{what} {path} does not restore ({type(exc).__name__}: {str(exc)[:150]}); remove it "
                            f"to train from scratch") from None

    # ---- shared
    def log(self, rec: dict) -> None:
        """Append ``rec`` to ``metrics.jsonl`` and hand it to the progress callback."""
        with open(self.dir / METRICS_FILE, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")
        if self.on_progress is not None:
            self.on_progress(rec)

    def elapsed(self) -> float:
        """Training seconds so far, this call's included."""
        return self.seconds + time.perf_counter() - self._t_start

    def _bank_time(self) -> None:
        now = time.perf_counter()
        self.seconds += now - self._t_start
        self._t_start = now

    def checkpoint(self) -> None:
        """Save the training state with the wall time up to now."""
        self._bank_time()
        self.save()

    def run(self) -> Any:
        """Step the env until ``after_step`` returns a result or the budget is spent (then None)."""
        env, buf, rng = self.env, self.buffer, self.rng
        obs, _ = env.reset(seed=episode_seed(self.episode_base, self.episode))
        self._t_start = time.perf_counter()
        t_log, step_log = self._t_start, self.step
        metrics: dict[str, float] = {}
        ep_return = 0.0
        every = self.checkpoint_every
        next_save = None if every is None else (self.step // every + 1) * every
        try:
            while self.step < self.budget:
                action = self.explore(obs)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                buf.add(obs, action, reward, next_obs, terminated, truncated)
                self.step += 1
                ep_return += reward
                ended = terminated or truncated
                if ended:
                    self.episode += 1
                    self.last_return, ep_return = ep_return, 0.0
                    obs, _ = env.reset(seed=episode_seed(self.episode_base, self.episode))
                else:
                    obs = next_obs
                if self.step - self.attempt_start >= self.learning_starts and self.step % self.update_every == 0:
                    metrics = self.learner.update(buf.sample(self.batch_size, rng))
                if self.step % self.log_every == 0:
                    now = time.perf_counter()
                    self.log({"kind": "train", "step": self.step, "episodes": self.episode,
                              **self.train_record(metrics),
                              "env_steps_per_s": (self.step - step_log) / max(now - t_log, 1e-9)})
                    t_log, step_log = now, self.step
                result = self.after_step()
                if result is not None:
                    self._bank_time()
                    return result
                if next_save is not None and self.step >= next_save and (ended or not self.checkpoint_at_episode_end):
                    self.checkpoint()
                    next_save = (self.step // every + 1) * every
        except KeyboardInterrupt:
            if not self.checkpoint_at_episode_end:  # else the last save between episodes stands
                self.checkpoint()  # atomic: a second Ctrl-C leaves the previous checkpoint
            raise
        if self.checkpoint_at_episode_end:
            self._bank_time()
        else:
            self.checkpoint()
        return None


def config_diff(saved: dict[str, Any], now: dict[str, Any], ignore: Sequence[str] = ()) -> list[str]:
    """How a saved training's options differ from the ones given now, one phrase per option (empty: none)."""
    return [f"{k}: {saved.get(k)!r} there, {now.get(k)!r} now" for k in sorted(set(saved) | set(now))
            if k not in ignore and saved.get(k) != now.get(k)]


def trim_metrics(path: Path, step: int, what: str) -> None:
    """Keep the metrics lines up to ``step`` (those a resumed state has seen); none for a fresh start (0)."""
    if path.exists():
        keep_jsonl_records(path, lambda rec: step > 0 and _number(rec.get("at_step", rec.get("step", 0))) <= step,
                           what)


def _number(x: Any) -> float:
    return x if isinstance(x, (int, float)) and not isinstance(x, bool) else float("inf")


def first_confirmed(candidates: Sequence[C], score: Callable[[C], float], confirm: Callable[[C], float],
                    lo: float, hi: float) -> tuple[C | None, list[tuple[C, float, bool]]]:
    """The band rule: the first candidate (in the given order) whose score and confirmed score lie in ``[lo, hi]``.

    Each candidate whose ``score`` is in the band is confirmed with ``confirm``
    (its score on fresh episodes, which played no part in choosing it), so the
    choice is not inflated by picking the luckiest evaluation.

    Returns:
        The chosen candidate (None if none was confirmed) and every confirmation
        made: ``(candidate, confirmed score, accepted)``.
    """
    tried = []
    for c in candidates:
        if not lo <= score(c) <= hi:
            continue
        value = confirm(c)
        accepted = lo <= value <= hi
        tried.append((c, value, accepted))
        if accepted:
            return c, tried
    return None, tried


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch CPU threads (None: leave them), then restore the previous number.

    The online updates and batched rollouts are small: a second intra-op thread
    gains little and costs much when other jobs share the cores.
    """
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
