"""``uges eval``: online episodes of a trained agent, saved in the run directory.

The target is a run directory (every training run in it with a ``last.pt``), one
training run (``RUN/train/<name>``: its ``last.pt``) or a checkpoint file
(``last.pt`` or ``checkpoints/NNNNNNN.pt``). The learner is rebuilt from the
checkpoint's resolved training config (env id and options included) the way
``uges train`` builds it, and its greedy policy runs E episodes from the fixed
evaluation seeds of :mod:`uges_cli.rollout.evaluation`, so evaluations of different runs
are paired. By default (``--starts held-out``) those are starts no training run
saw, neither in its data nor in its training-time evaluations, so a final score
is not read on the starts its learning curve was measured on.

Results go to ``RUN/eval/<train-name>.json`` (``<train-name>-<step>.json`` for a
periodic checkpoint), written atomically: return mean and spread, success rate,
episode length, the normalized score (0 = random, 100 = the reference optimum)
and the per-episode values. ``--video PATH`` writes one episode (the first
evaluation seed) seen from the env's top-down ``rgb_array`` camera as a GIF, or
as an MP4 when imageio is installed.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from uges_cli.config.eval import EvalConfig  # noqa: E402
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout.evaluation import EVAL_STARTS, EvalResult, evaluate, read_eval_result
from uges_cli.rollout.video import check_writable, record_episode, video_path
from uges_cli.run.run_dir import EVAL, TRAIN, RunDir
from uges_cli.storage.atomic import atomic_write_json, refuse_existing
from uges_cli.storage.checkpoints import CheckpointError, load_checkpoint  # noqa: F401  (re-exported)
from uges_cli.storage.run_paths import relativize, resolve_in_run


@dataclass
class Checkpoint:
    """A checkpoint to evaluate, and where its result goes."""

    path: Path
    train_dir: Path
    run_dir: Path | None
    periodic: bool  # checkpoints/NNNNNNN.pt rather than last.pt


@dataclass
class EvalOutput:
    """One evaluated checkpoint."""

    checkpoint: Path
    train_name: str
    step: int
    result: EvalResult
    path: Path
    video: Path | None
    record: dict[str, Any]


def find_checkpoints(target: Path) -> list[Checkpoint]:
    """The checkpoints a target names (see the module docstring).

    Raises:
        UgesError: nothing to evaluate there.
    """
    target = Path(target)
    if target.is_file():
        if target.suffix != ".pt":
            raise UgesError(f"{target} is not a checkpoint (.pt)")
        periodic = target.parent.name == "checkpoints"
        train_dir = target.parent.parent if periodic else target.parent
        return [Checkpoint(target, train_dir, _run_of(train_dir), periodic)]
    if not target.exists():
        raise UgesError(f"no run, training run or checkpoint at {target}")
    if (target / "last.pt").is_file():
        return [Checkpoint(target / "last.pt", target, _run_of(target), False)]
    if (target / "config.json").is_file():
        raise UgesError(f"nothing to evaluate in {target}: the training run has no last.pt yet")
    runs = sorted(d for d in (target / TRAIN).iterdir() if d.is_dir()) if (target / TRAIN).is_dir() else []
    found = [Checkpoint(d / "last.pt", d, target, False) for d in runs if (d / "last.pt").is_file()]
    if not found:
        what = f"{len(runs)} training run(s) without a last.pt" if runs else "no training runs"
        raise UgesError(f"nothing to evaluate in {target}: {what}")
    return found


def _run_of(train_dir: Path) -> Path | None:
    return train_dir.parent.parent if train_dir.parent.name == TRAIN else None


def result_path(ck: Checkpoint) -> Path:
    """``RUN/eval/<train-name>[-<step>].json`` (``TRAIN_DIR/eval/`` outside a run layout).

    The step of a periodic checkpoint is its file name (``checkpoints/0000500.pt`` -> ``-500``).
    """
    step = ""
    if ck.periodic:
        step = f"-{int(ck.path.stem)}" if ck.path.stem.isdigit() else f"-{ck.path.stem}"
    name = ck.train_dir.name + step
    base = ck.run_dir / EVAL if ck.run_dir is not None else ck.train_dir / EVAL
    return base / f"{name}.json"


def load_policy(path: Path, device: str = "cpu", expect_env: str | None = None):
    """Rebuild the learner of a checkpoint.

    Returns:
        ``(act, train_config_dict, step, env_id, env_options)``, where ``act``
        maps a batch of observations to a batch of actions.

    Raises:
        UgesError: unreadable checkpoint, another env than ``expect_env``, or a
            network that does not fit the env's observations.
    """
    import torch

    from uges_cli.algos.factory import algo_for, make_learner
    from uges_cli.commands.train import TrainConfig
    from uges_cli.envs.make import make_env

    hint = "evaluate another checkpoint, or train that run again with --force"
    state = load_checkpoint(path, required=("config", "step", "learner"), map_location=device, hint=hint)
    from uges_cli.config.saved_runs import checkpoint_config

    saved = checkpoint_config(state, path, hint)  # a torch file with uges' keys, but not their values: refused
    step = int(state["step"])
    env_id, env_options = saved.get("env_id"), dict(saved.get("env_options") or {})
    if not env_id:
        raise UgesError(f"{path}: its config records no env_id")
    if expect_env is not None and expect_env != env_id:
        raise UgesError(f"{path} is a checkpoint for {env_id}, not {expect_env}")
    known = {f.name for f in fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in saved.items() if k in known})
    cfg.device = device
    env = make_env(env_id, **env_options)
    try:
        obs_shape = tuple(env.observation_space.shape)
        space = env.action_space
    finally:
        env.close()
    # Checkpoints from before continuous control record no algo: they are discrete.
    cfg.algo = saved.get("algo") or "discrete-cql"
    if cfg.algo == "auto" or cfg.algo not in ("bc", algo_for(space)):  # behaviour cloning fits either space
        raise UgesError(f"{path} is a {cfg.algo} checkpoint, which cannot act in {env_id} ({space} actions)")
    learner = make_learner(cfg, obs_shape, space)
    try:
        learner.load_state_dict(state["learner"])
    except (RuntimeError, KeyError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise UgesError(f"{path} does not fit {env_id} with observations {obs_shape} ({first})") from None

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return learner.act(torch.as_tensor(obs, device=device)).cpu().numpy()

    return act, saved, step, env_id, env_options


def _training_refs(ck: Checkpoint, saved: dict[str, Any], env_id: str):
    """Reference scores for normalised returns: as the training run normalised them
    (its dataset's ``ref_min_score`` / ``ref_max_score`` where the env has none).

    A dataset that is gone leaves the env's own references; one that is there but
    unreadable is an error rather than a silent change of scale.
    """
    from uges_cli.data.minari_read import open_dataset
    from uges_cli.envs.reference import reference_scores
    from uges_cli.report.scoring import dataset_reference_scores

    stored = str(saved.get("dataset_path", ""))
    recorded = resolve_in_run(stored, ck.run_dir) if stored else Path("")  # relative: inside the run
    candidates = [recorded]
    if ck.run_dir is not None:
        candidates.insert(0, ck.run_dir / "datasets" / recorded.name)
    for path in candidates:
        if recorded.name and path.exists():
            try:
                return dataset_reference_scores(open_dataset(path).metadata, env_id)
            except UgesError as exc:  # scoring with other references would be a silent change of scale
                raise UgesError(f"cannot read the reference scores of the training dataset {path} ({exc}); "
                                f"repair or remove it (without it the env's own reference scores are used)") from None
    return reference_scores(env_id)


def evaluate_checkpoint(ck: Checkpoint, cfg: EvalConfig, out: Path | None = None,
                        video: Path | None = None, on_start: Callable[[Checkpoint], None] | None = None) -> EvalOutput:
    """Evaluate one checkpoint and write its JSON (and video); ``on_start`` once it has loaded."""
    dest = Path(out) if out is not None else result_path(ck)
    refuse_existing(dest, cfg.force, "evaluation")
    if ck.run_dir is not None:
        RunDir(ck.run_dir).prepare_to_write()  # a damaged manifest is refused before the evaluation runs
    if video is not None:
        video = video_path(video)
        refuse_existing(video, cfg.force, "video")
    act, saved, step, env_id, env_options = load_policy(ck.path, cfg.device, cfg.env)
    if on_start is not None:
        on_start(ck)
    seed = EVAL_STARTS[cfg.starts]
    res = evaluate(act, env_id, env_options, cfg.episodes, seed=seed, refs=_training_refs(ck, saved, env_id))
    rec: dict[str, Any] = {
        "train_run": ck.train_dir.name,
        "checkpoint": str(ck.path),
        "step": step,
        "env_id": env_id,
        "env_options": env_options,
        "sampler": saved.get("sampler"),
        "seed": saved.get("seed"),
        "dataset": saved.get("dataset"),
        "eval_seed": seed,
        "starts": cfg.starts,
        "time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        **res.to_dict(with_episodes=True),
    }
    vid = None
    if video is not None:
        vid, frames, ret = record_episode(act, env_id, env_options, video, seed=seed)
        rec["video"] = {"path": str(vid), "frames": frames, "return": ret}
    if ck.run_dir is not None:
        rec = relativize(rec, ck.run_dir)  # the run's own files relative to it (storage.run_paths)
    atomic_write_json(dest, rec)
    if ck.run_dir is not None:
        RunDir(ck.run_dir).record(
            "eval", config=asdict(cfg),
            inputs={"checkpoint": str(ck.path), "step": step},
            outputs={"eval": str(dest)} | ({"video": str(vid)} if vid else {}),
            result=res.to_dict(),
        )
    return EvalOutput(ck.path, ck.train_dir.name, step, res, dest, vid, rec)


def eval_run(cfg: EvalConfig, on_checkpoint: Callable[[Checkpoint], None] | None = None) -> list[EvalOutput]:
    """Evaluate what ``cfg.target`` names; one output per checkpoint.

    ``on_checkpoint`` is called as each checkpoint starts (after it loaded).

    Raises:
        UsageError: bad options (``--video`` or ``--out`` with several checkpoints).
        UgesError: nothing to evaluate, an unreadable checkpoint, another env,
            or an existing result without ``force``.
    """
    cfg.validate()
    cks = find_checkpoints(Path(cfg.target))
    if len(cks) > 1 and (cfg.video or cfg.out):
        raise UsageError(f"--video and --out need one training run or checkpoint; {cfg.target} holds {len(cks)}")
    for ck in cks:  # refuse before evaluating anything
        refuse_existing(Path(cfg.out) if cfg.out else result_path(ck), cfg.force, "evaluation")
    if cfg.video:
        refuse_existing(video_path(cfg.video), cfg.force, "video")
        check_writable(video_path(cfg.video))
    outs = []
    for ck in cks:
        outs.append(evaluate_checkpoint(ck, cfg, Path(cfg.out) if cfg.out else None,
                                        Path(cfg.video) if cfg.video else None, on_start=on_checkpoint))
    return outs


def is_current(path: Path, step: int, episodes: int, starts: str = "held-out") -> bool:
    """Whether an evaluation JSON exists for this checkpoint step, episode count and starts (``uges run`` skips it)."""
    try:
        d = read_eval_result(Path(path))
    except UgesError:  # missing or damaged: evaluated again, and the result replaced
        return False
    return (d.get("step") == step and d.get("episodes") == episodes and d.get("eval_seed") == EVAL_STARTS[starts]
            and isinstance(d.get("return_mean"), (int, float)) and not math.isnan(d["return_mean"]))
