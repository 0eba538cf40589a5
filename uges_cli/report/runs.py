"""Reading training runs from disk for ``uges report``: config, eval records, dataset composition.

A training run is a folder with ``config.json`` and ``metrics.jsonl`` (``RUN/train/<name>``);
its dataset's ``metadata.json`` tells how many successful expert and SOA trajectories
the mix held, and ``RUN/eval/<name>.json`` holds a separate ``uges eval`` if one was made.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from uges_cli.config.train import cell_label
from uges_cli.data.minari_ids import base_name
from uges_cli.data.minari_read import read_raw_metadata
from uges_cli.errors import UgesError, UsageError
from uges_cli.report.behaviour import Pool
from uges_cli.report.groups import RunRecord
from uges_cli.rollout.evaluation import read_eval_result
from uges_cli.run.run_dir import DATASETS, EVAL, TRAIN
from uges_cli.storage.run_paths import resolve_in_run

REPORT_DIR = "report"


def read_jsonl(path: Path, required: bool = False) -> list[dict[str, Any]]:
    """The records of a metrics log; a last line cut by an interruption is left out; none when it is missing.

    Raises:
        UgesError: binary, not UTF-8, a line other than a cut last one is not a JSON record,
            or empty where ``required`` (see :func:`uges_cli.report.metrics_log.read_metrics`).
    """
    from uges_cli.report.metrics_log import read_metrics

    if not path.exists():
        if required:
            raise UgesError(f"metrics log {path} is missing, but its training run has a checkpoint")
        return []
    return read_metrics(path, required=required)


def train_dirs(path: Path) -> list[Path]:
    """The training runs at ``path``: a run directory's ``train/*``, or ``path`` itself."""
    if (path / "config.json").is_file():
        return [path]
    if (path / TRAIN).is_dir():
        found = sorted(p for p in (path / TRAIN).iterdir() if (p / "config.json").is_file())
        if not found:
            raise UgesError(f"no training runs in {path} ({path / TRAIN} has none with a config.json)")
        return found
    if not path.exists():
        raise UgesError(f"no run directory {path}")
    raise UgesError(f"{path} is neither a run directory (no {TRAIN}/ folder) nor a training run (no config.json)")


def run_root(train_dir: Path) -> Path | None:
    """The run directory holding ``RUN/train/<name>``, or None when laid out otherwise."""
    return train_dir.parent.parent if train_dir.parent.name == TRAIN else None


def _dataset_meta(cfg: dict[str, Any], train_dir: Path) -> dict[str, Any]:
    """metadata.json of the dataset a run trained on (also when the run directory moved)."""
    candidates = []
    root = run_root(train_dir)
    if cfg.get("dataset_path"):  # relative: inside the run directory (storage.run_paths); absolute: as it is
        candidates.append(resolve_in_run(cfg["dataset_path"], root))
    if root is not None and cfg.get("dataset_path"):
        candidates.append(root / DATASETS / Path(cfg["dataset_path"]).name)
    for c in candidates:
        meta = read_raw_metadata(c)
        if meta:
            return meta
    return {}


def _with_mean_return(pool: Pool, meta: dict[str, Any]) -> Pool:
    """``pool`` with its mean return (normalised by the dataset's reference scores, where it has them)."""
    mean = ((meta.get("uges") or {}).get("stats") or {}).get("mean_return")
    if not isinstance(mean, (int, float)):
        return pool
    lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
    norm = 100.0 * (mean - lo) / (hi - lo) if isinstance(lo, (int, float)) and isinstance(hi, (int, float)) \
        and hi != lo else None
    return pool._replace(mean_return=float(mean), normalized=norm)


def load_run(train_dir: Path) -> tuple[RunRecord, float | None]:
    """One training run as a :class:`RunRecord`, and its dataset's ``ref_max_score`` (or None)."""
    from uges_cli.config.saved_runs import read_training_config

    cfg = read_training_config(train_dir / "config.json")  # a JSON object of the right types, or one line
    if not cfg.get("env_id"):
        raise UgesError(f"{train_dir / 'config.json'} records no env_id")
    meta = _dataset_meta(cfg, train_dir)
    root = run_root(train_dir)
    comp = (meta.get("uges") or {}).get("composition") or {}
    sources = comp.get("sources") or {}

    def pool(role: str) -> Pool | None:
        src = sources.get(role)
        if not isinstance(src, dict) or not isinstance(src.get("available_episodes"), int):
            return None
        found = Pool(str(src.get("dataset_id", role)), int(src.get("available_successful", 0)),
                     int(src["available_episodes"]))
        if src.get("success_defined", True) is False and root is not None and isinstance(src.get("path"), str):
            found = _with_mean_return(found, read_raw_metadata(resolve_in_run(src["path"], root)))
        return found

    def count(role: str) -> int | None:
        src = sources.get(role)
        return int(src["successful"]) if isinstance(src, dict) and "successful" in src else None

    ds_name = base_name(Path(cfg.get("dataset_path") or cfg.get("dataset", "?")).name)
    # A run with a checkpoint has its first evaluation logged: an empty log is damaged, not new.
    records = read_jsonl(train_dir / "metrics.jsonl", required=(train_dir / "last.pt").exists())
    evals = [r for r in records if r.get("kind") == "eval"]
    # Each train line holds the expert share of the batches since the previous line (equal intervals
    # but perhaps the last): weighted by the steps each covers.
    shares, last = [], 0
    for r in records:
        if r.get("kind") == "train" and isinstance(r.get("expert_share"), (int, float)) and isinstance(
                r.get("step"), int):
            shares.append((float(r["expert_share"]), r["step"] - last))
            last = r["step"]
    weight = sum(w for _, w in shares)
    expert_share = sum(x * w for x, w in shares) / weight if weight > 0 else None
    final_eval = None
    if root is not None and (root / EVAL / f"{train_dir.name}.json").is_file():
        final_eval = read_eval_result(root / EVAL / f"{train_dir.name}.json")
    ref = meta.get("ref_max_score")
    record = RunRecord(
        name=train_dir.name, path=str(train_dir), sampler=cell_label(cfg.get("algo"), str(cfg.get("sampler", "?")), cfg.get("variant")),
        seed=int(cfg.get("seed", 0)), dataset=ds_name, env_id=str(cfg["env_id"]),
        expert_trajectories=count("expert") if sources else None,
        soa_trajectories=count("soa") if sources else None,
        evals=sorted(evals, key=lambda r: r.get("step", 0)), planned_steps=int(cfg.get("steps", 0)),
        final_eval=final_eval,
        pools={role: p for role in ("soa", "expert") if (p := pool(role)) is not None},
        expert_share=expert_share,
    )
    return record, float(ref) if ref is not None else None


def load_runs(paths: Sequence[Path]) -> tuple[list[RunRecord], float | None]:
    """Every training run under ``paths``, and the reference optimum's return recorded with their data."""
    if not paths:
        raise UsageError("give at least one run directory or training run")
    runs, refs = [], []
    seen = set()
    for p in paths:
        for d in train_dirs(Path(p)):
            key = d.resolve()
            if key in seen:
                continue
            seen.add(key)
            r, ref = load_run(d)
            runs.append(r)
            if ref is not None:
                refs.append(ref)
    envs = sorted({r.env_id for r in runs})
    ref_max = None
    if refs:
        ref_max = refs[0]
    elif len(envs) == 1:
        from uges_cli.envs.reference import reference_scores

        rs = reference_scores(envs[0])
        ref_max = rs.max_score if rs else None
    return runs, ref_max


def default_out(paths: Sequence[Path]) -> Path:
    """``<first run>/report``: the first path's run directory (or the training run's)."""
    first = Path(paths[0])
    if (first / "config.json").is_file():
        root = run_root(first)
        return (root or first) / REPORT_DIR
    return first / REPORT_DIR
