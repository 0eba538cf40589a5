"""Live training logs beside ``metrics.jsonl``: TensorBoard, Weights & Biases, CSV.

``metrics.jsonl`` is always written (the report and ``--resume`` read it); ``--logger``
adds any of :data:`LOGGERS` on top, fed the same records. Metric names carry a
namespace, as CleanRL and d3rlpy name theirs, so a dashboard groups them:

* ``train/...``: the learner's losses and statistics (``train/loss``, ``train/td_loss``,
  ``train/cql_loss``, ``train/q_mean``; CQL-SAC adds ``train/actor_loss``,
  ``train/temperature``, ``train/alpha``);
* ``uges/...``: the sampler (``uges/sigma``, ``uges/expert_share``, ``uges/eps``);
* ``eval/...``: online evaluation (``eval/return``, ``eval/return_std``,
  ``eval/success_rate``, ``eval/length``, ``eval/normalized_score``, ``eval/episodes``);
* ``perf/steps_per_s``: gradient steps per second.

Where each writes, inside the training run's folder ``RUN/train/NAME/``:

* ``tensorboard``: ``tensorboard/events.out.tfevents.*`` (``tensorboard --logdir RUN/train``);
* ``wandb``: ``wandb/`` (offline unless ``WANDB_MODE`` says otherwise, so a run
  never touches the network by default; ``wandb sync RUN/train/NAME/wandb/offline-run-*``
  uploads it later). The project is ``WANDB_PROJECT``, default ``uges``;
* ``csv``: ``metrics.csv``, one row per record, a column per metric (blank where a
  record does not have it), the header growing when a new metric first appears.

A resumed run drops what was logged past its checkpoint, as ``metrics.jsonl`` does:
TensorBoard through its own ``purge_step``, CSV by rewriting the file. A W&B run
is resumed under the same run id (kept in ``wandb/run-id``).

TensorBoard and W&B are optional extras (``pip install 'uges[tensorboard]'``,
``'uges[wandb]'``), imported only when asked for.
"""

from __future__ import annotations

import csv
import io
import math
import os
import uuid
from pathlib import Path
from typing import Any, Iterable, Protocol

from uges_cli.errors import UgesError, UsageError
from uges_cli.storage.atomic import atomic_write_text

#: The loggers ``--logger`` accepts.
LOGGERS = ("tensorboard", "wandb", "csv")

# metrics.jsonl key -> namespaced name, per record kind. Keys not listed go to
# train/<key> (train records: new learner statistics) or eval/<key>.
_TRAIN_NAMES = {
    "sigma": "uges/sigma",
    "expert_share": "uges/expert_share",
    "eps": "uges/eps",
    "steps_per_s": "perf/steps_per_s",
}
_EVAL_NAMES = {
    "return_mean": "eval/return",
    "return_std": "eval/return_std",
    "length_mean": "eval/length",
}
# Sampler statistics beside the ones above (UGES's quantile rule and expert budget).
_SAMPLER_KEYS = ("signal", "expert_budget", "budget_refusals")


def metric_names(record: dict[str, Any]) -> dict[str, float]:
    """The namespaced scalars of one ``metrics.jsonl`` record (``kind`` and ``step`` left out).

    Values that are not finite numbers (None, NaN, inf) are left out: a dashboard
    has nothing to plot for them.
    """
    kind = record.get("kind")
    out: dict[str, float] = {}
    for key, value in record.items():
        if key in ("kind", "step") or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if not math.isfinite(value):
            continue
        if kind == "eval":
            name = _EVAL_NAMES.get(key, f"eval/{key}")
        elif key in _SAMPLER_KEYS:
            name = f"uges/{key}"
        else:
            name = _TRAIN_NAMES.get(key, f"train/{key}")
        out[name] = float(value)
    return out


class MetricSink(Protocol):
    """One destination of the training records."""

    def log(self, step: int, scalars: dict[str, float]) -> None: ...

    def close(self) -> None: ...


def parse_loggers(names: Iterable[str] | str | None) -> list[str]:
    """Check and de-duplicate ``--logger`` values (also accepts ``"a,b"``), in the order given.

    Raises:
        UsageError: an unknown logger.
    """
    if names is None:
        return []
    if isinstance(names, str):
        names = [names]
    out: list[str] = []
    for item in names:
        for name in str(item).split(","):
            name = name.strip().lower()
            if not name:
                continue
            if name not in LOGGERS:
                raise UsageError(f"--logger must be one of {', '.join(LOGGERS)}, got {name!r}")
            if name not in out:
                out.append(name)
    return out


def _missing_extra(logger: str, package: str) -> UgesError:
    return UgesError(f"--logger {logger} needs the {package} package: pip install 'uges[{logger}]'")


def check_available(names: Iterable[str]) -> None:
    """Fail before training starts when a chosen logger's extra is not installed.

    Raises:
        UgesError: one line naming the extra to install.
    """
    import importlib.util

    for name in names:
        if name == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
            raise _missing_extra("tensorboard", "tensorboard")
        if name == "wandb" and importlib.util.find_spec("wandb") is None:
            raise _missing_extra("wandb", "wandb")


class TensorBoardSink:
    """Scalars into ``<dir>/tensorboard`` through torch's ``SummaryWriter``."""

    def __init__(self, out: Path, resume_step: int | None):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as e:  # torch's writer imports tensorboard itself
            raise _missing_extra("tensorboard", "tensorboard") from e
        # purge_step: TensorBoard hides every event at or after it that an earlier
        # (interrupted) writer left, so a resumed run shows one continuous curve.
        purge = None if resume_step is None else resume_step + 1
        self._writer = SummaryWriter(log_dir=str(out / "tensorboard"), purge_step=purge)

    def log(self, step: int, scalars: dict[str, float]) -> None:
        for name, value in scalars.items():
            self._writer.add_scalar(name, value, global_step=step)
        self._writer.flush()  # live: a dashboard open during training sees every line

    def close(self) -> None:
        self._writer.close()


class WandbSink:
    """A Weights & Biases run under ``<dir>/wandb``, offline unless ``WANDB_MODE`` is set."""

    def __init__(self, out: Path, run_name: str, config: dict[str, Any], resume_step: int | None):
        try:
            import wandb
        except ImportError as e:
            raise _missing_extra("wandb", "wandb") from e
        root = out / "wandb"
        root.mkdir(parents=True, exist_ok=True)
        id_file = root / "run-id"
        if resume_step is not None and id_file.exists():
            run_id = id_file.read_text().strip()
        else:
            run_id = uuid.uuid4().hex[:8]  # W&B's own ids are 8 lowercase alphanumerics
            atomic_write_text(id_file, run_id + "\n")
        mode = os.environ.get("WANDB_MODE", "offline")
        if mode in ("offline", "disabled"):
            os.environ.setdefault("WANDB_ERROR_REPORTING", "false")  # no crash reports over the network either
        self._run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", "uges"),
            name=run_name,
            id=run_id,
            resume="allow",
            dir=str(out),  # wandb makes its own wandb/ folder here
            config=config,
            mode=mode,
            reinit="create_new",
            settings=wandb.Settings(silent=True, console="off"),
        )

    def log(self, step: int, scalars: dict[str, float]) -> None:
        self._run.log(scalars, step=step)

    def close(self) -> None:
        self._run.finish()


class CsvSink:
    """``<dir>/metrics.csv``: ``step`` then one column per metric, in order of first appearance."""

    def __init__(self, out: Path, resume_step: int | None):
        self.path = out / "metrics.csv"
        self._columns: list[str] = []
        self._rows: list[dict[str, Any]] = []
        if self.path.exists() and resume_step is not None:
            with open(self.path, newline="") as f:
                reader = csv.DictReader(f)
                self._columns = [c for c in (reader.fieldnames or []) if c != "step"]
                self._rows = [r for r in reader if r.get("step", "").isdigit() and int(r["step"]) <= resume_step]
        self._rewrite()

    def _rewrite(self) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["step", *self._columns], restval="", lineterminator="\n")
        w.writeheader()
        w.writerows(self._rows)
        atomic_write_text(self.path, buf.getvalue())

    def log(self, step: int, scalars: dict[str, float]) -> None:
        row = {"step": step, **{k: repr(v) for k, v in scalars.items()}}
        self._rows.append(row)
        new = [k for k in scalars if k not in self._columns]
        if new:  # a metric seen for the first time: the header grows, so write the file anew
            self._columns += new
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=["step", *self._columns], restval="", lineterminator="\n").writerow(row)

    def close(self) -> None:
        pass


class Loggers:
    """The chosen sinks, fed every ``metrics.jsonl`` record; a context manager that closes them."""

    def __init__(self, sinks: list[MetricSink]):
        self.sinks = sinks

    def log(self, record: dict[str, Any]) -> None:
        """Send one record (``{"kind": ..., "step": ..., ...}``) to every sink, with namespaced names."""
        if not self.sinks:
            return
        scalars = metric_names(record)
        for sink in self.sinks:
            sink.log(int(record["step"]), scalars)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()
        self.sinks = []

    def __enter__(self) -> "Loggers":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_loggers(names: Iterable[str] | None, out: Path, *, run_name: str, config: dict[str, Any],
                 resume_step: int | None = None) -> Loggers:
    """Open the loggers ``names`` (see :data:`LOGGERS`) for the training run in ``out``.

    Args:
        names: logger names (none: a no-op :class:`Loggers`).
        out: the training run's folder.
        run_name: the run's name (W&B's run name).
        config: the resolved configuration (W&B's run config).
        resume_step: the checkpoint's step when resuming (what was logged after it is dropped).

    Raises:
        UsageError: an unknown logger.
        UgesError: a logger's extra is not installed.
    """
    chosen = parse_loggers(list(names or []))
    check_available(chosen)
    sinks: list[MetricSink] = []
    try:
        for name in chosen:
            if name == "tensorboard":
                sinks.append(TensorBoardSink(out, resume_step))
            elif name == "wandb":
                sinks.append(WandbSink(out, run_name, config, resume_step))
            else:
                sinks.append(CsvSink(out, resume_step))
    except BaseException:
        Loggers(sinks).close()
        raise
    return Loggers(sinks)


__all__ = ["LOGGERS", "Loggers", "metric_names", "open_loggers", "parse_loggers", "check_available"]
