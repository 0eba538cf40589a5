"""``uges export-dataset``: a uges (Minari) dataset written in another library's format.

``--format lerobot``: the LeRobot v3.0 layout (:func:`uges_cli.data.lerobot_format.write_lerobot`),
which ``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=OUT)`` loads, and
``uges collect --import OUT`` reads back as it was.
"""

from __future__ import annotations

from pathlib import Path

from uges_cli.config.export import ExportDatasetConfig
from uges_cli.data import lerobot_format as lr
from uges_cli.data.minari_read import open_dataset
from uges_cli.errors import UgesError, UsageError
from uges_cli.run.run_dir import RunDir, resolve_dataset

#: Frames per second where the env says nothing (uges data has no clock: timestamps are frame / fps).
DEFAULT_FPS = 10


def _env_fps(env_id: str | None, kwargs: dict) -> int | None:
    """The env's ``render_fps`` (its metadata), or None where the env cannot be made or has none."""
    if env_id is None:
        return None
    from uges_cli.envs.make import make_env

    try:
        env = make_env(env_id, **kwargs)
    except (UsageError, UgesError):
        return None
    try:
        fps = env.metadata.get("render_fps")
    finally:
        env.close()
    return int(fps) if isinstance(fps, (int, float)) and fps > 0 else None


def export_dataset(cfg: ExportDatasetConfig, run: RunDir | None = None) -> lr.WriteResult:
    """Write the dataset ``cfg.dataset`` in ``cfg.format`` at ``cfg.out``.

    Raises:
        UsageError: bad options.
        UgesError: no such dataset, spaces the format cannot hold, or ``cfg.out`` exists (without force).
    """
    cfg.validate()
    path = resolve_dataset(cfg.dataset, run)
    reader = open_dataset(path)
    out = Path(str(cfg.out)).expanduser()
    if out.exists() and not cfg.force:
        raise UgesError(f"{out} already exists (use --force to replace it)")
    lr.writable_spaces(reader.observation_space, reader.action_space, str(path))
    spec = reader.env_spec
    env_id = spec.id if spec is not None else None
    fps = cfg.fps or _env_fps(env_id, dict(spec.kwargs) if spec is not None else {}) or DEFAULT_FPS
    source = {"path": str(path.absolute()), "dataset_id": reader.dataset_id, "env_id": env_id,
              **({"content_hash": reader.content_hash} if reader.content_hash else {})}
    return lr.write_lerobot(out, reader.iter_episodes(), observation_space=reader.observation_space,
                            action_space=reader.action_space, fps=fps, task=cfg.task or env_id or reader.dataset_id,
                            env_spec=spec, source=source, force=cfg.force)
