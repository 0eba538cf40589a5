"""What a uges dataset records beside its arrays, and what a reader recovers when it is missing.

* :func:`step_infos`: the per-step ``infos`` every episode is written with
  (``is_success`` and the labels of :data:`LABEL_INFO_KEYS`, which survive Minari's
  own tools, unlike HDF5 attributes);
* :func:`fill_derived`: an episode's ``return``, ``success`` and labels from its
  rewards and infos, for datasets that lost (or never had) uges' attributes;
* :func:`provenance`: Minari's provenance fields of ``metadata.json``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from uges_cli.data.episodes import Episode

#: Per-step info keys that say whether an episode succeeded (Gymnasium-Robotics, D4RL ports, uges).
SUCCESS_INFO_KEYS = ("is_success", "success")
#: The per-episode labels that training reads (``role`` splits D_SOA from D_H, ``source`` stands in
#: where there is no role, ``operator`` names who drove a human episode), and the per-step info
#: each one is written to as well: T+1 copies of its UTF-8 bytes. ``minari combine`` drops
#: episode attributes but copies infos, so a combined dataset still trains with ``--sampler uges``.
LABEL_INFO_KEYS = {"source": "uges_source", "role": "uges_role", "operator": "uges_operator"}
#: Info keys that follow an episode's labels, never carried over as the env's own infos.
_LABELLED_KEYS = frozenset(SUCCESS_INFO_KEYS) | frozenset(LABEL_INFO_KEYS.values())


def fill_derived(meta: dict[str, Any], rewards: np.ndarray, infos: dict[str, Any]) -> None:
    """Set the ``return``, ``success`` and labels an episode's attributes lack, from its rewards and infos."""
    fill_labels(meta, infos)
    if "return" not in meta:
        meta["return"] = float(np.sum(rewards, dtype=np.float64))
    if "success" not in meta:
        for key in SUCCESS_INFO_KEYS:
            flags = infos.get(key) if isinstance(infos, dict) else None
            if flags is not None and np.size(flags):
                meta["success"] = bool(np.asarray(flags).reshape(-1)[-1])  # the last step's, as gym reports it
                break


def fill_labels(meta: dict[str, Any], infos: Any) -> None:
    """Set the labels of :data:`LABEL_INFO_KEYS` that ``meta`` lacks from the episode's infos, where present."""
    if not isinstance(infos, dict):
        return
    for label, key in LABEL_INFO_KEYS.items():
        values = infos.get(key)
        if label not in meta and values is not None and np.size(values):
            meta[label] = _text(np.asarray(values).reshape(-1)[0])


def label_infos(ep: Episode) -> dict[str, np.ndarray]:
    """``{info key: [T+1] bytes}`` for each label of :data:`LABEL_INFO_KEYS` the episode has.

    The values are those its attributes get: ``source``, then the extras (an extra
    ``source`` replaces it, as in the attributes). A label it lacks (no role outside a
    mix, no operator outside human data) gets no info, as it gets no attribute.
    """
    labels = {"source": ep.source, **(ep.extra or {})}
    out = {}
    for label, key in LABEL_INFO_KEYS.items():
        if labels.get(label) is not None:
            raw = str(labels[label]).encode("utf-8", "surrogateescape")
            out[key] = np.full(ep.length + 1, raw, dtype=f"S{max(len(raw), 1)}")
    return out


def _text(value: Any) -> str:
    return value.decode("utf-8", "surrogateescape") if isinstance(value, bytes) else str(value)


def provenance(env_spec: gym.envs.registration.EnvSpec | None) -> dict[str, Any]:
    """Minari's provenance fields: what to install to recover the env, the code, a contact.

    ``requirements`` name uges when the env is uges' own (``uges/Monolith-v0``: its
    entry point lives in ``uges_cli``) and MuJoCo for MuJoCo envs, so a Minari user
    knows what ``recover_environment()`` needs. ``code_permalink`` is the project's
    URL where the package declares one, else the uges version that wrote the data.
    ``author_email`` comes from ``EMAIL`` (the variable git and mail
    tools read); an empty set otherwise, as Minari's own default.
    """
    import os
    from importlib import metadata as importlib_metadata

    from uges_cli import __version__

    entry = str(getattr(env_spec, "entry_point", "") or "")
    requirements = []
    if entry.startswith("uges_cli"):
        requirements.append("uges")
    if entry.startswith("uges_cli") or "mujoco" in entry:
        requirements += ["gymnasium[mujoco]>=1.0", "mujoco>=3.1"]
    try:
        urls = importlib_metadata.metadata("uges").get_all("Project-URL") or []
    except importlib_metadata.PackageNotFoundError:
        urls = []
    link = next((u.split(",", 1)[1].strip() for u in urls if "," in u), None)
    if link is None:  # the run's manifest.json records the exact git commit
        link = f"uges {__version__}"
    out: dict[str, Any] = {"requirements": requirements, "code_permalink": link,
                           "author_email": {os.environ["EMAIL"]} if os.environ.get("EMAIL") else set()}
    if env_spec is not None:
        out["eval_env_spec"] = env_spec.to_json()  # evaluation runs on the env the data came from
    return out


def numeric_infos(info: dict) -> dict[str, Any]:
    """The entries of one step's ``info`` that a dataset keeps: real scalars (bool, int, float).

    The success and label keys are left out: a stored episode's ``is_success`` and
    ``uges_*`` infos follow its labels.
    """
    out = {}
    for k, v in info.items():
        if k in _LABELLED_KEYS or not isinstance(k, str):
            continue
        if isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating)) or (
                isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "biuf"):
            out[k] = v
    return out


def infos_arrays(per_step: list[dict]) -> dict[str, np.ndarray]:
    """``{key: [T+1]}`` from T+1 filtered infos; a key missing at some step reads NaN there.

    MuJoCo envs report their reward terms only on steps, not on reset, so a key
    present on some steps only is kept with NaN where the env did not report it.
    """
    keys = sorted({k for info in per_step for k in info})
    out = {}
    for k in keys:
        if all(k in info for info in per_step):
            out[k] = np.asarray([info[k] for info in per_step])
        else:
            out[k] = np.asarray([float(info.get(k, np.nan)) for info in per_step], dtype=np.float64)
    return out


def stored_infos(infos: Any, length: int) -> dict[str, np.ndarray]:
    """The per-step infos read from a dataset that an :class:`Episode` carries on (not the success flags
    nor the labels, which are written again from the episode's own)."""
    if not isinstance(infos, dict):
        return {}
    return {k: np.asarray(v) for k, v in infos.items()
            if k not in _LABELLED_KEYS and isinstance(v, np.ndarray) and v.ndim == 1 and len(v) == length + 1}


def step_infos(ep: Episode) -> dict[str, np.ndarray]:
    """The per-step ``infos`` an episode is stored with: T+1 entries (the reset's, then each step's).

    ``is_success`` is there whenever the episode's success is defined: True at the last
    step of a successful episode, as Gymnasium envs report it (and as Monolith does). It is what carries the success
    label through Minari's own tools (``minari combine`` keeps infos but drops
    uges' per-episode attributes), and so do the labels of :func:`label_infos`. An
    episode's own recorded infos (``ep.infos``, numeric arrays of T+1 entries, e.g.
    Monolith's ``distance``) are stored beside them.
    """
    t = ep.length
    infos = {k: np.asarray(v) for k, v in (getattr(ep, "infos", None) or {}).items() if len(v) == t + 1}
    if ep.success is not None:  # an undefined success must read back as undefined, not False
        flags = np.zeros(t + 1, dtype=bool)
        flags[-1] = bool(ep.success)
        infos["is_success"] = flags
    infos.update(label_infos(ep))
    return infos
