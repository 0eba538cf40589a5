"""The training config a run saved: reading and checking ``config.json`` and checkpoints, and resuming from them."""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from uges_cli.config.schema import flag_of
from uges_cli.config.train import RESUMABLE_CHANGES, TrainConfig
from uges_cli.errors import UgesError, UsageError
from uges_cli.storage.checkpoints import CheckpointError
from uges_cli.storage.textfiles import check_fields, read_json_object


def resume_config(train_dir, given: dict[str, Any]) -> tuple[TrainConfig, int | None]:
    """The configuration that continues the training run in ``train_dir``: its ``config.json``.

    Args:
        train_dir: ``RUN/train/NAME``.
        given: options the user gave besides ``--resume``; only :data:`RESUMABLE_CHANGES`
            (``--steps``) may differ from the saved ones.

    Returns:
        The config (``resume`` set) and the torch thread count the run was trained with.

    Raises:
        UsageError: not a training run folder, or options that differ from the saved ones.
        UgesError: the folder has no ``config.json`` (nothing was trained there).
    """
    from pathlib import Path

    from uges_cli.errors import UgesError

    train_dir = Path(train_dir)
    if train_dir.parent.name != "train":
        raise UsageError(f"--resume {train_dir}: not a training run folder (RUN/train/NAME)")
    path = train_dir / "config.json"
    if not path.exists():
        raise UgesError(f"nothing to resume: {path} does not exist")
    saved = read_training_config(path)
    cfg = TrainConfig.from_dict(saved)
    by_name = {f.name: f for f in fields(TrainConfig)}
    differ = [k for k, v in given.items() if k not in RESUMABLE_CHANGES and v != getattr(cfg, k)
              and not (k == "algo" and v == "auto") and not (k == "name" and v == train_dir.name)]
    if differ:
        flags = ", ".join(flag_of(by_name[k]) for k in differ)
        raise UsageError(f"cannot resume {train_dir} with a different {flags}: its config.json fixes them "
                         f"(only {', '.join(flag_of(by_name[k]) for k in RESUMABLE_CHANGES[:1])} may change)")
    changes = {k: v for k, v in given.items() if k in RESUMABLE_CHANGES}
    cfg = replace(cfg, **changes, name=train_dir.name, resume=True, force=False)
    threads = saved.get("torch_threads")
    return cfg, int(threads) if isinstance(threads, int) else None


def train_config(given: dict[str, Any], train_run: str | None, run):
    """The config of one ``uges train`` call, and the run it trains in.

    ``--resume`` with a training run (``RUN/train/NAME``, a NAME in ``run``, or
    ``--name``) reads that run's ``config.json`` (see :func:`resume_config`);
    otherwise the options given are the configuration.

    Returns:
        ``(config, run, threads)``: ``threads`` is the saved torch thread count on resume, else None.
    """
    from pathlib import Path

    from uges_cli.run.run_dir import RunDir

    if train_run is not None and not given.get("resume"):
        raise UsageError(f"{train_run}: a training run folder is for --resume (uges train --resume {train_run})")
    if not (given.get("resume") and (train_run is not None or given.get("name"))):
        return TrainConfig(**given), run, None
    as_path = train_run is not None and ("/" in train_run or Path(train_run).is_dir())
    folder = Path(train_run) if as_path else run.train_dir(train_run or given["name"])
    cfg, threads = resume_config(folder, {k: v for k, v in given.items() if k != "resume"})
    return cfg, RunDir(folder.parent.parent), threads


def resume_hint(cfg: TrainConfig, run) -> str | None:
    """``uges train --resume RUN/train/NAME`` once the run has a checkpoint to continue from, else None."""
    import shlex

    from uges_cli.data.minari_ids import base_name
    from uges_cli.run.run_dir import resolve_dataset

    name = cfg.name or cfg.run_name(base_name(resolve_dataset(cfg.dataset, run).name))
    folder = run.train_dir(name)
    return f"uges train --resume {shlex.quote(str(folder))}" if (folder / "last.pt").exists() else None


def read_training_config(path: Path) -> dict[str, Any]:
    """A training run's ``config.json``: a JSON object in UTF-8 whose known keys have their types.

    Raises:
        UgesError: one line naming the file and what is wrong; the file was not used.
    """
    return check_training_config(read_json_object(path, "training config"), path, "training config")


def check_training_config(saved: dict[str, Any], path: Path, what: str) -> dict[str, Any]:
    """``saved`` (a training run's resolved config) when its known keys have their types.

    Raises:
        UgesError: one line naming ``path``, the key and what it holds instead.
    """
    types = {f.name: _json_types(f.type) for f in fields(TrainConfig)}
    return check_fields(saved, path, what, **{k: t for k, t in types.items() if t is not None},
                        env_id=str, env_options=dict, dataset_hash=str, dataset_path=str, torch_threads=int)


def checkpoint_config(state: dict[str, Any], path: Path, hint: str = "") -> dict[str, Any]:
    """The training config a checkpoint holds (a JSON object in its ``config``), its types checked.

    Raises:
        CheckpointError: the config is not a JSON object of the right types, or the step is
            not a whole number; the checkpoint was not loaded.
    """
    tail = f"; it was not loaded ({hint})" if hint else "; it was not loaded"
    raw = state.get("config")
    try:
        saved = json.loads(raw) if isinstance(raw, (str, bytes)) else None
    except ValueError:
        saved = None
    if not isinstance(saved, dict):
        raise CheckpointError(f"checkpoint {path} has an unreadable config (not a JSON object){tail}")
    step = state.get("step")
    if "step" in state and (isinstance(step, bool) or not isinstance(step, int) or step < 0):
        raise CheckpointError(f"checkpoint {path} has step {step!r}, not a whole number{tail}")
    if "learner" in state and not isinstance(state["learner"], dict):
        raise CheckpointError(f"checkpoint {path} holds no network weights (its learner is not a table){tail}")
    try:
        return check_training_config(saved, path, "checkpoint config")
    except UgesError as exc:
        raise CheckpointError(f"{exc}{tail}") from None


def _json_types(annotation: Any) -> tuple[type, ...] | None:
    """The JSON types a field annotated ``annotation`` may hold in config.json (None: not checked)."""
    known = {"list": (list,), "dict": (dict,), "float": (int, float), "int": (int,), "bool": (bool,), "str": (str,)}
    kinds: tuple[type, ...] = ()
    for part in str(annotation).split("|"):
        part = part.strip().split("[")[0]
        if part == "None":
            continue
        if part not in known:
            return None
        kinds += known[part]
    return kinds or None
