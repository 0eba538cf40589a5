"""Is this output current? One comparison of a saved config with the wanted one, for every output kind.

An output on disk (a training run, a dataset) is kept when the config it was
made with equals the config asked for now, up to keys that cannot change its
bits. Which keys those are depends on the kind of output and is stated here
once: :func:`training_run_ignores` and :data:`DATASET_IGNORES`. The comparison
itself is :func:`changed`, used by ``uges train --resume``, by ``uges run``'s
cells and by its datasets.
"""

from __future__ import annotations

import json
from typing import Any, Iterable, Mapping

from uges_cli.config.train import RESUMABLE_CHANGES, options_without_effect
from uges_cli.storage.atomic import to_json

#: A dataset's config keys that do not change its bits: ``force`` is how it was asked for, ``author`` who asked,
#: ``hold`` when the teleop window closed.
DATASET_IGNORES = frozenset({"force", "author", "hold"})


def training_run_ignores(sampler: str | None) -> frozenset[str]:
    """A training run's config keys that do not change its bits.

    What may change on a resume (:data:`RESUMABLE_CHANGES`: the step budget,
    loggers), the name (it is the folder the run was found in, so it matches by
    construction; a run started without one saved None), where the dataset lies
    (what it holds is ``dataset_hash``, compared: a moved run directory still
    resumes), and the options that ``sampler`` does not read.
    """
    return frozenset(RESUMABLE_CHANGES) | {"name", "dataset_path"} | options_without_effect(sampler)


def json_round_trip(d: Any) -> Any:
    """What a saved config (or a manifest entry) holds for the same data."""
    return json.loads(to_json(d))


def changed(saved: Mapping[str, Any], wanted: Mapping[str, Any], ignored: Iterable[str] = (),
            wanted_only: bool = False) -> list[str]:
    """The keys whose values differ between ``saved`` and ``wanted``, sorted; empty when the output is current.

    Args:
        saved: the config the output was made with (as read back from JSON).
        wanted: the config asked for now (JSON-compatible values: see :func:`json_round_trip`).
        ignored: keys that do not change the output.
        wanted_only: compare only the keys of ``wanted`` (it leaves out what the
            saved config resolved, such as learner defaults); else a key in one
            config only is a difference.
    """
    skip = set(ignored)
    keys = set(wanted) if wanted_only else set(saved) | set(wanted)
    return sorted(k for k in keys if k not in skip and saved.get(k) != wanted.get(k))


def describe(saved: Mapping[str, Any], wanted: Mapping[str, Any], keys: Iterable[str]) -> str:
    """``key: saved -> wanted, ...`` for an error message."""
    return ", ".join(f"{k}: {saved.get(k)!r} -> {wanted.get(k)!r}" for k in keys)


__all__ = ["DATASET_IGNORES", "training_run_ignores", "json_round_trip", "changed", "describe"]
