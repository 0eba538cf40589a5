"""``uges mix``: build SOA + expert datasets sized in successful trajectories.

A mix at ratio ``a:b`` holds ``u*a`` successful trajectories from the
sub-optimal agent's dataset and ``u*b`` from the expert's (the paper's 5:1).
The choice of episodes is seeded (see :mod:`uges_cli.data.mixing`); every
episode keeps its ``source`` label and gains three attributes:

* ``role``: ``soa`` or ``expert``, the side of the mix it came from (the
  trainer splits D_SOA and D_H by it);
* ``origin``: the id of the dataset it was read from;
* ``origin_episode``: its index there.

SOA episodes are written first, then expert ones, each in increasing original
index. The mix's metadata.json holds ``uges.composition`` (ratio asked for and
achieved, seed, and per side the source's id, path, content hash and counts);
the manifest entry also lists the chosen episode indices.

Several ``expert_trajectories`` make a sweep: one dataset per value, named
``<name>-e<K>``, e.g. ``mix-e10``, ``mix-e20``. Everything is checked (sources,
sizes, existing outputs) before the first dataset is written.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from uges_cli.config.mix import MixConfig
from uges_cli.data.dataset_stats import DatasetStats
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_read import DatasetReader, open_dataset
from uges_cli.data.minari_write import write_dataset
from uges_cli.data.mixing import (
    DEFAULT_RATIO,
    MixSize,
    Selection,
    check_available,
    mix_size,
    parse_ratio,
    select_episodes,
)
from uges_cli.data.validate import check_episode
from uges_cli.errors import UgesError, UsageError
from uges_cli.run.run_dir import RunDir, default_author, resolve_dataset
from uges_cli.storage.atomic import to_json
from uges_cli.storage.run_paths import resolve_in_run, run_relative


@dataclass
class MixResult:
    """One dataset that ``mix`` wrote.

    Attributes:
        path: the dataset folder.
        content_hash: its content hash.
        stats: counts over its episodes (per source label too).
        composition: the ``uges.composition`` block of its metadata.
        seconds: time spent writing it.
    """

    path: Path
    content_hash: str
    stats: DatasetStats
    composition: dict[str, Any]
    seconds: float


@dataclass
class _Source:
    """One side of the mix, opened and indexed."""

    role: str
    path: Path
    reader: DatasetReader
    success: np.ndarray  # [n_episodes] bool; all True where success is not defined
    steps: np.ndarray  # [n_episodes] int64
    #: False for a dense task collected without --success-return: no episode has a defined
    #: success, so every episode is eligible and the mix is counted in trajectories.
    success_defined: bool = True

    @property
    def label(self) -> str:
        return f"{'SOA' if self.role == 'soa' else 'expert'} dataset {self.reader.dataset_id} ({self.path})"

    @property
    def successful(self) -> int:
        return int(self.success.sum())


@dataclass
class _Plan:
    """One output, fully decided before anything is written."""

    dest: Path
    size: MixSize
    ratio_requested: str
    selections: dict[str, Selection]
    #: the output already exists with exactly this composition (a rerun after a kill)
    already_made: bool = False


def _open_source(role: str, ref: str, run: RunDir) -> _Source:
    path = resolve_dataset(ref, run)
    reader = open_dataset(path)
    metas = reader.episode_metadata()
    defined = any("success" in m for m in metas)
    # Where no episode defines success (a dense task), every episode counts as eligible.
    success = np.array([bool(m.get("success", False)) or not defined for m in metas], dtype=bool)
    steps = np.array([int(m.get("total_steps", 0)) for m in metas], dtype=np.int64)
    src = _Source(role, path, reader, success, steps, success_defined=defined)
    if len(metas) == 0:
        raise UgesError(f"{src.label} is empty (0 episodes)")
    if src.successful == 0:
        raise UgesError(f"{src.label} has no successful trajectories ({len(metas)} episodes)")
    return src


def _check_compatible(soa: _Source, expert: _Source) -> None:
    if soa.path.resolve() == expert.path.resolve():
        raise UsageError(f"--soa and --expert are the same dataset ({soa.path})")
    a, b = soa.reader, expert.reader
    if a.env_id != b.env_id:
        raise UgesError(f"sources are for different envs: {soa.label} is {a.env_id}, {expert.label} is {b.env_id}")
    for what in ("observation_space", "action_space"):
        sa, sb = getattr(a, what), getattr(b, what)
        if sa != sb:
            raise UgesError(
                f"sources have different {what.replace('_', ' ')}s: {soa.label} has {sa}, {expert.label} has {sb}"
            )


def _plan(cfg: MixConfig, run: RunDir, soa: _Source, expert: _Source) -> list[_Plan]:
    names = dict(soa_name=soa.label, expert_name=expert.label)
    sizes: list[tuple[MixSize, str]] = []
    if cfg.ratio is None and cfg.soa_trajectories is not None and cfg.expert_trajectories:
        # Both sizes: the ratio of each output is theirs (e.g. fixed SOA data, 1x..5x expert data).
        for k in cfg.expert_trajectories:
            size = MixSize(cfg.soa_trajectories, k)
            check_available(size, soa.successful, expert.successful, **names)
            sizes.append((size, size.ratio_text))
    else:
        ratio = parse_ratio(cfg.ratio or DEFAULT_RATIO)
        for k in cfg.expert_trajectories or [None]:
            size = mix_size(ratio, soa.successful, expert.successful,
                            soa_trajectories=cfg.soa_trajectories, expert_trajectories=k, **names)
            sizes.append((size, ratio.text))

    plans = []
    for name, (size, requested) in zip(cfg.output_names(), sizes):
        dest = run.dataset_path(name)
        for src in (soa, expert):
            if dest.resolve() == src.path.resolve():
                raise UsageError(f"the output {dest} is the {src.label}: choose another --name")
        selections = {
            src.role: select_episodes(src.success, n, seed=cfg.seed, role=src.role,
                                      include_unsuccessful=cfg.include_unsuccessful)
            for src, n in ((soa, size.soa), (expert, size.expert))
        }
        plan = _Plan(dest, size, requested, selections)
        if dest.exists() and not cfg.force:
            # The same mix of the same sources (a sweep killed part-way and run again) is kept
            # as it is; anything else under that name is refused, before anything is written.
            if not _is_this_mix(dest, _composition(plan, cfg, [soa, expert], run), run):
                raise UgesError(f"dataset {dest} already exists (use --force to replace it, or --name)")
            plan.already_made = True
        plans.append(plan)
    return plans


def _is_this_mix(dest: Path, composition: dict[str, Any], run: RunDir) -> bool:
    """Whether the dataset at ``dest`` is a complete mix with exactly this composition.

    The sources' paths are compared as the folders they name: a mix made before paths
    were recorded relative to the run directory (absolute ones) is the same mix.
    """
    try:
        made = open_dataset(dest).uges.get("composition")
    except UgesError:
        return False
    return _same_places(made, run) == _same_places(json.loads(to_json(composition)), run)


def _same_places(composition: Any, run: RunDir) -> Any:
    """``composition`` with each source's ``path`` as an absolute path (relative ones: from the run)."""
    if not isinstance(composition, dict) or not isinstance(composition.get("sources"), dict):
        return composition
    sources = {role: {**s, "path": os.path.abspath(resolve_in_run(s["path"], run.path))}
               if isinstance(s, dict) and isinstance(s.get("path"), str) else s
               for role, s in composition["sources"].items()}
    return {**composition, "sources": sources}


def _composition(plan: _Plan, cfg: MixConfig, sources: list[_Source], run: RunDir) -> dict[str, Any]:
    per_source = {}
    for src in sources:
        sel = plan.selections[src.role]
        per_source[src.role] = {
            "role": src.role,
            "dataset_id": src.reader.dataset_id,
            "path": run_relative(src.path, run.path),  # relative inside the run (storage.run_paths)
            "content_hash": src.reader.content_hash or None,
            "trajectories": len(sel),
            "successful": sel.successful,
            "unsuccessful": sel.unsuccessful,
            "steps": int(src.steps[sel.indices].sum()),
            "available_episodes": len(src.success),
            "available_successful": src.successful,
            **({} if src.success_defined else {"success_defined": False}),
        }
    # Only a mix of sources without a success rule says so (sparse-task mixes stay as they were).
    counted = ({} if all(s.success_defined for s in sources)
               else {"counted_in": "trajectories (success not defined: dense task without --success-return)"})
    return {
        **counted,
        "ratio_requested": plan.ratio_requested,
        "ratio_achieved": plan.size.ratio_value,
        "ratio_achieved_counts": plan.size.ratio_text,
        "seed": cfg.seed,
        "include_unsuccessful": cfg.include_unsuccessful,
        "sources": per_source,
    }


def _mixed_episodes(
    sources: list[_Source], plan: _Plan, on_episode: Callable[[], None] | None
) -> Iterator[Episode]:
    """SOA then expert episodes, each in increasing original index, relabelled; one chunk in memory."""
    for src in sources:
        indices = plan.selections[src.role].indices
        for i, ep in zip(indices, src.reader.iter_episodes(indices)):
            # At the door: actions outside the spaces, NaN/inf, counts (data/validate.py).
            check_episode(ep, int(i), src.reader.observation_space, src.reader.action_space,
                          f"dataset {src.reader.dataset_id}")
            # Checked while streaming, so a disagreement aborts the write before the mix exists.
            if ep.length != int(src.steps[i]):
                raise UgesError(f"{src.reader.dataset_id}: episode {int(i)} has {ep.length} steps, "
                                f"its metadata says {int(src.steps[i])}")
            ep.extra = {**ep.extra, "role": src.role, "origin": src.reader.dataset_id, "origin_episode": int(i)}
            yield ep
            if on_episode is not None:
                on_episode()


def mix(
    cfg: MixConfig,
    run: RunDir,
    on_progress: Callable[[Path, int, int], None] | None = None,
) -> list[MixResult]:
    """Write the mix (or the sweep of mixes) that ``cfg`` describes into ``run``.

    Args:
        cfg: the options.
        run: the run directory; sources are looked up there, outputs go to its datasets.
        on_progress: called as ``(dataset folder, episodes written, episodes in it)``,
            once before the first episode of each output and after each episode.

    Returns:
        One result per dataset written, in the order of ``cfg.output_names()``.

    Raises:
        UsageError: bad options (ratio, sizes, names).
        UgesError: a source is missing, empty, for another env or spaces, has
            too few successful trajectories; an output exists without ``force``.
            All of these are raised before anything is written.
    """
    cfg.validate()
    run.prepare_to_write()  # a damaged manifest is refused, dead writers' temporary mixes removed
    soa = _open_source("soa", cfg.soa, run)
    expert = _open_source("expert", cfg.expert, run)
    _check_compatible(soa, expert)
    sources = [soa, expert]
    plans = _plan(cfg, run, soa, expert)

    meta = expert.reader.metadata
    if "ref_min_score" not in meta or "ref_max_score" not in meta:
        meta = soa.reader.metadata  # same env: the SOA source's reference scores serve as well
    results = []
    for plan in plans:
        composition = _composition(plan, cfg, sources, run)
        if plan.already_made:
            made = open_dataset(plan.dest)
            if not _recorded(run, plan.dest):
                _record(run, cfg, sources, plan, composition, made.content_hash, made.stats())
            results.append(MixResult(plan.dest, made.content_hash, made.stats(), composition, 0.0))
            continue
        total = sum(len(s) for s in plan.selections.values())
        done = [0]

        def tick(dest: Path = plan.dest, total: int = total) -> None:
            done[0] += 1
            if on_progress is not None:
                on_progress(dest, done[0], total)

        if on_progress is not None:
            on_progress(plan.dest, 0, total)
        t0 = time.perf_counter()
        c = composition["sources"]
        digest, stats = write_dataset(
            plan.dest,
            _mixed_episodes(sources, plan, tick),
            observation_space=soa.reader.observation_space,
            action_space=soa.reader.action_space,
            env_spec=soa.reader.env_spec,
            algorithm_name="mix",
            description=(
                f"uges mix of {c['soa']['successful']} {'successful ' if 'counted_in' not in composition else ''}"
                f"SOA trajectories from {soa.reader.dataset_id} "
                f"and {c['expert']['successful']} from the expert dataset {expert.reader.dataset_id} "
                f"(ratio {plan.size.ratio_text}, seed {cfg.seed}). Each episode's 'role' attribute "
                f"(soa or expert) says which side it belongs to."
            ),
            author=default_author(),
            ref_min_score=meta.get("ref_min_score"),
            ref_max_score=meta.get("ref_max_score"),
            uges_metadata={"source_policy": "mix", "seed": cfg.seed, "composition": composition},
            force=cfg.force,
            dataset_id=run.dataset_id_of(plan.dest),
        )
        seconds = time.perf_counter() - t0
        _record(run, cfg, sources, plan, composition, digest, stats)
        results.append(MixResult(plan.dest, digest, stats, composition, seconds))
    return results


def _recorded(run: RunDir, dest: Path) -> bool:
    """Whether the manifest has a ``mix`` entry that wrote ``dest``."""
    rel = str(dest.relative_to(run.path))
    return any(e.get("command") == "mix" and (e.get("outputs") or {}).get("dataset") == rel
               for e in run.manifest().get("entries", []))


def _record(run: RunDir, cfg: MixConfig, sources: list[_Source], plan: _Plan, composition: dict[str, Any],
            digest: str, stats: DatasetStats) -> None:
    """The manifest entry of one mix output."""
    run.record(
        "mix",
        config=asdict(cfg),
        inputs={
            src.role: {"dataset": str(src.path), "dataset_id": src.reader.dataset_id,
                       "content_hash": src.reader.content_hash or None}
            for src in sources
        },
        outputs={"dataset": str(plan.dest.relative_to(run.path)), "content_hash": digest},
        composition=composition,
        selected={role: sel.indices.tolist() for role, sel in plan.selections.items()},
        stats=stats.to_dict(),
    )
