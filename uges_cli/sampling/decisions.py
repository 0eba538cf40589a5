"""Every sampling decision of a training run, in ``RUN/train/<name>/decisions.npz``.

One row per gradient step: ``step`` (1-based), ``expert_share`` (share of D_H
transitions in that step's batch: 0 or 1 for UGES and the shuffled control),
``signal`` and ``eps`` (the uncertainty signal and threshold the decision used;
NaN for samplers that use none). Arrays are float32 / int32, so a 50,000-step run
takes under a megabyte. The file is rewritten atomically at every checkpoint, so
it always matches ``last.pt``; a resumed run reloads it, drops rows past the
checkpoint and goes on.

Helpers read it back for the matched controls (:func:`matched_share`,
:func:`matched_expert_batches`) and summarise timing (:func:`run_lengths`,
:func:`timing_stats`) for tests and reports.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uges_cli.errors import UgesError

FILENAME = "decisions.npz"
_FIELDS = ("step", "expert_share", "signal", "eps")


class DecisionLog:
    """Collects per-step decisions in memory and saves them next to the checkpoints.

    Args:
        path: the ``decisions.npz`` file.
        sampler: the sampler's name, stored with the rows.
        rule: a one-line description of its rule (e.g. ``Threshold.describe()``).
    """

    def __init__(self, path: Path, sampler: str, rule: str = ""):
        self.path = Path(path)
        self.sampler = sampler
        self.rule = rule
        self._rows: dict[str, list] = {k: [] for k in _FIELDS}

    def append(self, step: int, expert_share: float, signal: float, eps: float) -> None:
        """Record one step's decision."""
        for k, v in zip(_FIELDS, (step, expert_share, signal, eps)):
            self._rows[k].append(v)

    def resume_from(self, step: int) -> None:
        """Load the saved rows up to ``step`` (those after it are redone by the resumed run).

        Raises:
            UgesError: the file is missing rows up to ``step`` (it does not belong to the checkpoint).
        """
        if not self.path.exists():
            raise UgesError(f"cannot resume: {self.path} is missing (it is written with every checkpoint)")
        d = read_decisions(self.path)
        keep = d.step <= step
        if int(keep.sum()) != step:
            raise UgesError(f"cannot resume: {self.path} holds {int(keep.sum())} decisions up to step {step}")
        for k in _FIELDS:
            self._rows[k] = getattr(d, k)[keep].tolist()

    def save(self) -> None:
        """Write all rows so far, atomically."""
        from uges_cli.storage.atomic import atomic_save

        arrays = {
            "step": np.asarray(self._rows["step"], dtype=np.int32),
            "expert_share": np.asarray(self._rows["expert_share"], dtype=np.float32),
            "signal": np.asarray(self._rows["signal"], dtype=np.float32),
            "eps": np.asarray(self._rows["eps"], dtype=np.float32),
            "sampler": np.asarray(self.sampler),
            "rule": np.asarray(self.rule),
        }

        def write(tmp: str) -> None:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)

        atomic_save(self.path, write, what="decisions log")


@dataclass(frozen=True)
class Decisions:
    """A decisions log read back (arrays of equal length, one entry per step)."""

    step: np.ndarray
    expert_share: np.ndarray
    signal: np.ndarray
    eps: np.ndarray
    sampler: str
    rule: str

    @property
    def share(self) -> float:
        """Mean expert share over the run."""
        return float(self.expert_share.mean()) if len(self.step) else 0.0

    @property
    def expert_batches(self) -> int:
        """Whole expert batches (steps whose batch came entirely from D_H)."""
        return int((self.expert_share >= 1.0).sum())


def read_decisions(path: Path) -> Decisions:
    """Read a ``decisions.npz`` (or the one inside a training run folder).

    Raises:
        UgesError: missing or unreadable.
    """
    path = Path(path)
    if path.is_dir():
        path = path / FILENAME
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):  # a .npy file: one array, not the log's arrays
            raise ValueError("one array, not the arrays of a decisions log")
        with z:
            d = Decisions(z["step"], z["expert_share"], z["signal"], z["eps"], str(z["sampler"]), str(z["rule"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as e:
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        if not path.is_file():
            raise UgesError(f"cannot read the decisions log {path}: {first}") from None
        kind = "is empty" if path.stat().st_size == 0 else f"is not a decisions log ({first})"
        raise UgesError(f"decisions log {path} {kind} (the file is damaged)") from None
    arrays = {k: getattr(d, k) for k in _FIELDS}
    n = len(d.step) if d.step.ndim == 1 else -1
    bad = next((k for k, a in arrays.items() if a.ndim != 1 or len(a) != n or a.dtype.kind not in "iuf"), None)
    if bad is not None:
        a = arrays[bad]
        raise UgesError(f"decisions log {path}: {bad!r} is a {a.dtype} array of shape {a.shape}, not one number "
                        f"per step like 'step' (the file is damaged)")
    return d


def matched_share(path: Path) -> float:
    """The mean expert share of the run whose decisions are at ``path`` (for ``ratio`` matched to it)."""
    return read_decisions(path).share


def matched_expert_batches(path: Path, total_steps: int) -> int:
    """Expert batches a ``total_steps`` run needs to match the run at ``path``.

    The same count when the runs have equal length, else the same share of steps.
    """
    d = read_decisions(path)
    if len(d.step) == total_steps:
        return d.expert_batches
    return int(round(d.share * total_steps))


def run_lengths(expert: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lengths of the runs of consecutive expert and of consecutive D_SOA steps."""
    e = np.asarray(expert, dtype=bool)
    if len(e) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    edges = np.flatnonzero(np.diff(e.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    lengths = np.diff(np.concatenate([starts, [len(e)]]))
    kinds = e[starts]
    return lengths[kinds], lengths[~kinds]


@dataclass(frozen=True)
class TimingStats:
    """How expert batches are spread over steps.

    Attributes:
        share: expert share of the steps.
        switch_rate: share of consecutive steps whose pools differ (1 = strict
            alternation; independent decisions at share p give 2p(1-p)).
        switch_ratio: ``switch_rate / (2p(1-p))``: about 1 for independent
            decisions, near 2 or above for alternation, near 0 for long blocks.
        longest_expert_run: the most consecutive expert steps.
        mean_expert_run: mean length of the expert runs (independent decisions:
            ``1 / (1 - p)``).
    """

    share: float
    switch_rate: float
    switch_ratio: float
    longest_expert_run: int
    mean_expert_run: float


def timing_stats(expert: np.ndarray) -> TimingStats:
    """:class:`TimingStats` of a 0/1 (or boolean) per-step expert sequence."""
    e = np.asarray(expert, dtype=bool)
    p = float(e.mean()) if len(e) else 0.0
    switch = float(np.mean(e[1:] != e[:-1])) if len(e) > 1 else 0.0
    indep = 2 * p * (1 - p)
    runs, _ = run_lengths(e)
    return TimingStats(p, switch, switch / indep if indep > 0 else math.nan,
                       int(runs.max()) if len(runs) else 0, float(runs.mean()) if len(runs) else 0.0)


def run_length_text(expert: np.ndarray, max_items: int = 40) -> str:
    """A compact run-length encoding, e.g. ``S12 E1 S30 E2 ...`` (S: D_SOA steps, E: expert)."""
    e = np.asarray(expert, dtype=bool)
    if len(e) == 0:
        return ""
    edges = np.flatnonzero(np.diff(e.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    lengths = np.diff(np.concatenate([starts, [len(e)]]))
    items = [f"{'E' if e[s] else 'S'}{n}" for s, n in zip(starts, lengths)]
    more = len(items) - max_items
    return " ".join(items[:max_items]) + (f" ... (+{more} runs)" if more > 0 else "")
