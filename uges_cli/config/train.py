"""``uges train``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields, replace
from typing import Any

from uges_cli.config.schema import (
    MAX_ACTION_SAMPLES,
    MAX_BATCH,
    MAX_CRITICS,
    MAX_EVAL_EPISODES,
    MAX_LAYERS,
    MAX_LOSS_ELEMENTS,
    MAX_PARAMETERS,
    MAX_QUANTILES,
    MAX_SEED,
    MAX_STEPS,
    MAX_WIDTH,
    MAX_WINDOW,
    check_bounds,
    flag_of,
    option,
)
from uges_cli.errors import UsageError

ALGOS = ("auto", "discrete-cql", "cql-sac", "bc")
#: Learners without a Q-ensemble (nothing a UGES rule could read, no CQL options).
NO_ENSEMBLE = ("bc",)


def learner_label(algo: str | None, sampler: str) -> str:
    """How runs are named and grouped: the sampler, or ``bc-<sampler>`` for behaviour cloning."""
    return f"{algo}-{sampler}" if algo in NO_ENSEMBLE else sampler


def cell_label(algo: str | None, sampler: str, variant: str | None) -> str:
    """:func:`learner_label`, then ``-<variant>`` where the run has one."""
    base = learner_label(algo, sampler)
    return f"{base}-{variant}" if variant else base


def sampler_entry(entry: str) -> tuple[dict[str, Any], str | None]:
    """A recipe's ``train.samplers`` entry -> the config values it sets, and its part of the run's variant.

    ``bc-<sampler>``: behaviour cloning of what ``<sampler>`` draws (``bc-soa-only``: of D_SOA);
    ``ratio:<share>``: the ratio sampler at that expert share, tagged ``x<share>`` (a share curve is
    a list of them beside ``ratio`` at ``match:uges``); ``uges:<rule>``: UGES with that threshold rule,
    tagged with it (``uges-calibrated`` beside ``uges`` at the recipe's rule, which the matched controls
    copy); any other entry: a sampler of the recipe's learner.

    Raises:
        UsageError: a ``ratio:`` share that is not a number in [0, 1].
    """
    for algo in NO_ENSEMBLE:
        if entry.startswith(algo + "-"):
            return {"algo": algo, "sampler": entry[len(algo) + 1:]}, None
    if entry.startswith("uges:"):
        from uges_cli.sampling.uges import RULES

        rule = entry[len("uges:"):]
        if rule not in RULES:
            raise UsageError(f"train.samplers: {entry!r}: uges:<rule> takes one of {', '.join(RULES)}, got {rule!r}")
        return {"sampler": "uges", "threshold": rule}, rule
    if entry.startswith("ratio:"):
        text = entry[len("ratio:"):]
        try:
            share = float(text)
        except ValueError:
            share = math.nan
        if not 0.0 <= share <= 1.0:
            raise UsageError(f"train.samplers: {entry!r}: ratio:<share> takes an expert share in [0, 1], got {text!r}")
        return {"sampler": "ratio", "expert_ratio": share}, f"x{share:g}"
    return {"sampler": entry}, None


def reads_option(algo: str | None, sampler: str, key: str) -> bool:
    """Whether a run of this learner and sampler reads option ``key`` (a sweep over it changes the run)."""
    if algo in NO_ENSEMBLE and key in BC_IGNORES:
        return False
    return key not in SAMPLER_OPTIONS or sampler in SAMPLER_OPTIONS[key]


def variant_part(key: str, value: Any) -> str:
    """How a swept option's value shows in a run's variant: ``alpha0.1``, ``hidden64x64``, ``target-update100``."""
    from uges_cli.config.schema import field_map, flag_of

    name = flag_of(field_map(TrainConfig)[key]).removeprefix("--") if key in field_map(TrainConfig) else key
    if isinstance(value, bool):
        text = "on" if value else "off"
    elif isinstance(value, float):
        text = f"{value:g}"
    elif isinstance(value, (list, tuple)):
        text = "x".join(str(v) for v in value)
    else:
        text = str(value).replace(":", "-")
    return f"{name}{text}"
#: Options that only one learner reads (a non-default value for the other is an error).
DISCRETE_ONLY = ("n_quantiles", "target_update_interval")
CONTINUOUS_ONLY = ("actor_lr", "n_action_samples", "auto_alpha", "alpha_threshold", "actor_reduction",
                   "actor_bc_steps")
#: Options behaviour cloning does not read (it has no critics, targets or conservative term).
BC_IGNORES = DISCRETE_ONLY + CONTINUOUS_ONLY + ("alpha", "n_critics", "gamma", "precision")
#: Config fields that may differ between a run and its resume.
RESUMABLE_CHANGES = ("steps", "resume", "force", "loggers")
#: Options only some samplers read. A change to one of them leaves the other samplers'
#: runs valid: `uges run` keeps them and `--resume` accepts them (a recipe that tries
#: another UGES rule retrains only UGES and its matched controls).
SAMPLER_OPTIONS: dict[str, tuple[str, ...]] = {
    "threshold": ("uges",), "threshold_scale": ("uges",), "uges_quantile": ("uges",), "uges_window": ("uges",),
    "expert_budget": ("uges",), "calibration_steps": ("uges",), "expert_ratio": ("ratio",),
    "match": ("shuffled", "schedule"), "schedule": ("schedule",), "rw_temperature": ("return-weighted",),
    "uw_temperature": ("uncertainty-weighted",), "expert_floor": ("uncertainty-weighted",),
    "uw_refresh_every": ("uncertainty-weighted",),
}
#: A training run's name becomes a folder of RUN/train: one word, no path separators.
_RUN_NAME_RE = re.compile(r"^[A-Za-z0-9][-\w.]*$")


def options_without_effect(sampler: str | None) -> frozenset[str]:
    """The :data:`SAMPLER_OPTIONS` that ``sampler`` does not read (none for an unknown sampler)."""
    if sampler is None:
        return frozenset()
    return frozenset(k for k, users in SAMPLER_OPTIONS.items() if sampler not in users)


def parse_widths(text: str) -> list[int]:
    """``--hidden 256,256`` -> ``[256, 256]``."""
    try:
        widths = [int(w) for w in text.split(",") if w.strip()]
    except ValueError:
        raise UsageError(f"--hidden takes comma-separated positive integers, got {text!r}") from None
    if not widths or min(widths) <= 0:
        raise UsageError(f"--hidden takes comma-separated positive integers, got {text!r}")
    return widths


def _logger_names(values: list[str]) -> list[str]:
    from uges_cli.report.loggers import parse_loggers

    return parse_loggers(values)


def _threshold_text(value: float) -> str:
    """A recipe's ``threshold = 16`` as the CLI's ``--threshold 16``."""
    return f"{value:g}"


def _expert_ratio_value(value: Any) -> float | str:
    """``--expert-ratio``: a share in [0, 1] (a float), or ``match:<sampler>`` kept as that text."""
    from uges_cli.sampling import MATCH_PREFIX, parse_expert_ratio

    parsed = parse_expert_ratio(value)
    return MATCH_PREFIX + parsed if isinstance(parsed, str) else parsed


def algo_defaults(algo: str) -> dict[str, Any]:
    """The values the options left at None take for ``algo``: the learner's own defaults."""
    if algo == "discrete-cql":
        from uges_cli.algos.cql import DiscreteCQLConfig as D

        return {"batch_size": 32, "lr": D.lr, "alpha": D.alpha}
    if algo == "bc":
        from uges_cli.algos.bc import BCConfig

        return {"batch_size": 32, "lr": BCConfig.lr, "alpha": 0.0}
    from uges_cli.algos.cql_sac import CQLSACConfig as C

    return {"batch_size": 256, "lr": C.critic_lr, "actor_lr": C.actor_lr, "alpha": C.conservative_weight}


@dataclass
class TrainConfig:
    """Options of ``uges train`` (None: the learner's default, see :func:`algo_defaults`).

    Each field's help says what it is; ``config.json`` of a training run holds
    these fields resolved (``algo`` decided, Nones filled).
    """

    dataset: str = option("mix", help="Dataset: its name in --run-dir, its id, or a path.")
    algo: str = option("auto", help="auto (by the actions) | discrete-cql | cql-sac | bc (behaviour cloning).")
    sampler: str = option(
        "uges", help="naive | uges | soa-only | expert-only | ratio | shuffled | schedule | failures-removed | "
                     "return-weighted | uncertainty-weighted.")
    threshold: str = option(
        "detrended", help="UGES rule: detrended | quantile | calibrated | running-mean | a number, "
                          "Algorithm 1's eps in units of Q (the paper: 16).",
        file_type=float, parse_file=_threshold_text)
    threshold_scale: float = option(
        1.0, help="With --threshold running-mean: expert batch when sigma > scale x running mean.",
        positive=True)
    uges_quantile: float = option(
        0.8, help="detrended, quantile: eps is this quantile of the recent signal; calibrated: of the "
                  "calibration steps' signal.",
        interval=(0, 1, "()"))
    uges_window: int = option(500, help="detrended, quantile: steps of signal eps reads (and of decisions, "
                                        "for the budget).", minimum=2,
                       maximum=MAX_WINDOW)
    expert_budget: float | None = option(
        None, help="Most expert share over the last --uges-window decisions \\[default: 0.25 detrended, "
                   "quantile; none otherwise].", interval=(0, 1, "(]"))
    calibration_steps: int = option(
        200, help="calibrated: the first steps, whose signal sets eps, held after them.", positive=True,
        maximum=MAX_WINDOW)
    expert_ratio: float | str = option(
        0.5, cli_type=str, parse=_expert_ratio_value, file_type=str, parse_file=_expert_ratio_value,
        help="ratio: expert share of every batch, or match:<sampler> (that sampler's run's share).")
    match: str = option("uges", help="shuffled, schedule: the sampler whose run's expert batches they place "
                                     "anew.")
    schedule: str = option(
        "decaying", help="schedule: front-loaded (the first steps) | decaying (falling linearly to zero).")
    rw_temperature: float = option(0.1, help="return-weighted: softmax temperature of returns.",
                                   positive=True)
    uw_temperature: float = option(
        1.0, help="uncertainty-weighted: T of p ~ exp(z / T); negative down-weights uncertain ones.")
    expert_floor: float = option(
        0.1, help="uncertainty-weighted: least share of each batch drawn from D_H.", interval=(0, 1, "[]"))
    uw_refresh_every: int = option(
        100, help="uncertainty-weighted: steps between measurements of the spread.", positive=True,
        maximum=MAX_STEPS)
    steps: int = option(50_000, help="Gradient steps.", positive=True, maximum=MAX_STEPS)
    seed: int = option(0, help="Seeds network init and the sampler.", minimum=0, maximum=MAX_SEED)
    batch_size: int | None = option(None, help="\\[default: 32 discrete-cql, 256 cql-sac]", positive=True,
                                    maximum=MAX_BATCH)
    n_critics: int = option(10, flag="--critics", help="Ensemble size M.", positive=True, maximum=MAX_CRITICS)
    n_quantiles: int = option(200, flag="--quantiles",
                              help="discrete-cql: QR-DQN quantiles per action (1 = mean Q).", positive=True,
                              maximum=MAX_QUANTILES)
    lr: float | None = option(None, help="Critic learning rate \\[default: 1e-4 discrete-cql, 3e-4 cql-sac].",
                              positive=True)
    gamma: float = option(0.99, interval=(0, 1, "(]"))
    alpha: float | None = option(
        None, help="CQL conservative weight \\[default: 4 discrete-cql (d3rlpy's QR Atari setting), "
                   "5 cql-sac (d3rlpy's CQL)].", minimum=0)
    target_update_interval: int = option(500, flag="--target-update",
                                         help="discrete-cql: steps between target-network copies.", positive=True,
                                         maximum=MAX_STEPS)
    hidden: list[int] = option(
        factory=lambda: [256, 256], cli_type=str, cli_default="256,256", parse=parse_widths,
        help="Hidden widths of each network, comma-separated.",
        positive=True, maximum=MAX_WIDTH, max_items=MAX_LAYERS)
    actor_lr: float | None = option(None, help="Actor learning rate \\[default: 1e-4].", positive=True)
    n_action_samples: int = option(10, flag="--action-samples",
                                   help="Actions sampled per state for CQL's logsumexp.", positive=True,
                                   maximum=MAX_ACTION_SAMPLES)
    auto_alpha: bool = option(
        True, flag="--auto-alpha/--fixed-alpha",
        help="Learn CQL's Lagrange multiplier, as d3rlpy does.", off_help="Keep CQL's Lagrange multiplier at 1.")
    alpha_threshold: float = option(10.0, help="The conservative gap the Lagrangian aims for.")
    actor_reduction: str = option(
        "min", help="The actor maximises the critics' min (pessimistic) or mean.")
    actor_bc_steps: int = option(
        0, help="Warm start: first steps whose actor clones the data, not maximising Q.",
        minimum=0, maximum=MAX_STEPS)
    precision: str = option(
        "auto", help="auto | fp32 | bf16 for cql-sac's sampled actions and image encoders (auto: bf16 with "
                     "AVX512-BF16).")
    eval_every: int = option(5000, help="Steps between online evaluations (0: start and end only).", minimum=0,
                             maximum=MAX_STEPS)
    eval_episodes: int = option(20, help="Episodes of each online evaluation (one env copy each).", positive=True,
                                maximum=MAX_EVAL_EPISODES)
    checkpoint_every: int = option(5000, positive=True, maximum=MAX_STEPS)
    log_every: int = option(500, help="Steps per metrics line.", positive=True, maximum=MAX_STEPS)
    loggers: list[str] = option(
        factory=list, flag="--logger", metavar="NAME", cli_type=list[str], parse=_logger_names,
        help="Live logs: tensorboard | wandb | csv, repeatable (extras uges\\[tensorboard], uges\\[wandb]).")
    variant: str | None = option(
        None, help="A tag of this run's options (set by a recipe's sweep), part of its name.")
    name: str | None = option(None, help="Training run name \\[default: <dataset>-<sampler>[-<variant>]-s<seed>].")
    device: str = option("cpu", help="cpu or cuda.")
    resume: bool = option(False, help="Continue from the last checkpoint (train_run may name the run).")
    force: bool = option(False, help="Discard a run of the same name and start again.")

    def validate(self) -> None:
        """Raise UsageError on bad values (the one check for the CLI, recipes and config files).

        Every option's value is checked whatever the sampler and the UGES rule: an option
        they do not read must still hold a value it could (``--threshold-scale -1`` is
        refused with the default rule too).
        """
        check_bounds(self)  # first: every number in its declared range, whatever the other options
        self._check_sizes()
        if self.algo not in ALGOS:
            raise UsageError(f"unknown algo {self.algo!r} (known: {', '.join(ALGOS)})")
        from uges_cli.sampling import EXPERT_BATCH_CONTROLS, NEEDS_ENSEMBLE, SAMPLERS, SCHEDULES, parse_expert_ratio
        from uges_cli.sampling.setup import threshold_of

        if self.sampler not in SAMPLERS:
            raise UsageError(f"unknown sampler {self.sampler!r} (known: {', '.join(SAMPLERS)})")
        threshold_of(self)
        parse_expert_ratio(self.expert_ratio)
        if self.match not in SAMPLERS or self.match in EXPERT_BATCH_CONTROLS:
            raise UsageError(f"--match must name the sampler whose run is matched (e.g. uges), got {self.match!r}")
        if self.schedule not in SCHEDULES:
            raise UsageError(f"--schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}")
        from uges_cli.sampling.per_transition import check_temperature

        check_temperature(self.uw_temperature)  # whatever the sampler, as every option's bounds
        if self.algo in NO_ENSEMBLE and self.sampler in (*NEEDS_ENSEMBLE, *EXPERT_BATCH_CONTROLS):
            raise UsageError(f"--algo {self.algo} has no Q-ensemble, so no uncertainty for --sampler {self.sampler}; "
                             f"use naive, soa-only, expert-only or ratio")
        if self.sampler in NEEDS_ENSEMBLE and self.n_critics < 2:
            raise UsageError(f"--sampler {self.sampler} needs an ensemble (--critics 2 or more): with "
                             f"{self.n_critics} critic sigma is 0 on every transition")
        if self.sampler == "uges" and threshold_of(self).rule == "calibrated" and self.calibration_steps >= self.steps:
            raise UsageError(f"--calibration-steps {self.calibration_steps} is not below --steps {self.steps}: "
                             f"--threshold calibrated would never hold its eps")
        if self.actor_reduction not in ("min", "mean"):
            raise UsageError(f"--actor-reduction must be min or mean, got {self.actor_reduction!r}")
        from uges_cli.algos.cql_sac import PRECISIONS

        if self.precision not in PRECISIONS:
            raise UsageError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.variant is not None and (not _RUN_NAME_RE.match(self.variant) or ".." in self.variant):
            raise UsageError(f"--variant must be one word of letters, digits, '-', '_' or '.' (it is part of a "
                             f"folder name), got {self.variant!r}")
        if self.name is not None and (not _RUN_NAME_RE.match(self.name) or ".." in self.name):
            raise UsageError(f"--name must be one word of letters, digits, '-', '_' or '.' "
                             f"(it names a folder of RUN/train), got {self.name!r}")
        check_device(self.device)
        self.loggers = _logger_names(self.loggers)  # a recipe's list is checked here

    def _check_sizes(self) -> None:
        """Refuse networks and batches that each fit their bounds but together could not be held.

        Counted without the input and output layers (the dataset decides them): the critics'
        hidden weights, and the QR-DQN loss's pairwise quantile terms per batch.
        """
        widths = list(self.hidden)
        params = self.n_critics * (sum(a * b for a, b in zip(widths, widths[1:])) + widths[-1] * self.n_quantiles)
        if params > MAX_PARAMETERS:
            raise UsageError(f"--critics {self.n_critics} x --hidden {','.join(map(str, widths))} x --quantiles "
                             f"{self.n_quantiles} is {params:,} critic weights; at most {MAX_PARAMETERS:,} fit "
                             f"in memory")
        batch = self.batch_size or 32  # the QR-DQN loss is discrete-cql's, whose default batch is 32
        elements = batch * self.n_critics * self.n_quantiles ** 2
        if elements > MAX_LOSS_ELEMENTS:
            raise UsageError(f"--batch-size {batch} x --critics {self.n_critics} x --quantiles {self.n_quantiles}^2 is "
                             f"{elements:,} loss terms per step; at most {MAX_LOSS_ELEMENTS:,} fit in memory")

    def resolved_for(self, action_space) -> "TrainConfig":
        """A copy for the dataset's ``action_space``: ``algo`` decided, Nones filled.

        Raises:
            UsageError: ``--algo`` does not fit the action space, or an option of
                the other learner was given.
        """
        from uges_cli.algos.factory import algo_for

        if self.algo in NO_ENSEMBLE:  # fits either action space; reads none of the critics' options
            filled = {k: v for k, v in algo_defaults(self.algo).items() if getattr(self, k) is None}
            return replace(self, **filled)
        algo = algo_for(action_space)
        if self.algo not in ("auto", algo):
            kind = "Discrete" if algo == "discrete-cql" else "continuous (Box)"
            raise UsageError(f"--algo {self.algo} does not fit this dataset: its actions are {kind}; "
                             f"use --algo {algo} (or auto)")
        other = CONTINUOUS_ONLY if algo == "discrete-cql" else DISCRETE_ONLY
        by_name = {f.name: f for f in fields(self)}
        given = [k for k in other if getattr(self, k) != by_name[k].default]
        if given:
            raise UsageError(f"{', '.join(flag_of(by_name[k]) for k in given)}: not an option of "
                             f"{algo} (the learner for this dataset's actions)")
        filled = {k: v for k, v in algo_defaults(algo).items() if getattr(self, k) is None}
        return replace(self, algo=algo, **filled)

    def run_name(self, dataset_name: str) -> str:
        # A namespaced dataset (monolith/expert) names a flat folder: monolith-expert-uges-s0.
        # Behaviour cloning's runs carry the learner in their name: bc-naive, bc-soa-only, ...
        return self.name or f"{dataset_name.replace('/', '-')}-{self.label}-s{self.seed}"

    @property
    def label(self) -> str:
        """The run's group in reports: its learner and sampler, and its variant (``soa-only-alpha0.1``)."""
        return cell_label(self.algo, self.sampler, self.variant)

    def sibling_run_name(self, sampler: str, dataset_name: str) -> str:
        """The run name of ``sampler``'s run on the same dataset and seed (what matched controls read; a
        behaviour-cloning control matches the CQL run, the only one with decisions)."""
        algo = "auto" if self.algo in NO_ENSEMBLE else self.algo
        return replace(self, sampler=sampler, name=None, algo=algo).run_name(dataset_name)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """A config from plain data (a saved ``config.json`` included), refusing unknown keys."""
        from uges_cli.config.schema import check_table

        return cls(**check_table({k: v for k, v in d.items() if k not in RECORDED}, cls, "", "train config"))


#: ``uges train --help``'s panels after the main one (dataset, sampler, steps, seed, the run): each is a
#: table of its own, as narrow as its options need, so the descriptions keep room at 80 columns.
HELP_PANELS = {
    "Sampler settings": ("threshold", "threshold_scale", "uges_quantile", "uges_window", "expert_budget",
                         "expert_ratio", "match", "rw_temperature"),
    "Learner": ("batch_size", "n_critics", "n_quantiles", "lr", "gamma", "alpha", "target_update_interval",
                "hidden", "precision"),
    "cql-sac (continuous actions)": CONTINUOUS_ONLY,
    "Evaluation and logs": ("eval_every", "eval_episodes", "checkpoint_every", "log_every", "loggers"),
}

#: Keys ``config.json`` records besides the options (what the run was trained on, and how).
RECORDED = ("dataset_path", "dataset_hash", "env_id", "env_options", "torch_threads")


def check_device(device: str, flag: str = "--device") -> None:
    """Raise UsageError unless ``device`` is a torch device that exists here (``cpu``, ``cuda``, ``cuda:N``)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise UsageError(f"{flag} {device}: not a torch device (cpu, cuda or cuda:N)") from None
    if dev.type == "cpu":
        return
    if dev.type != "cuda":
        raise UsageError(f"{flag} {device}: uges runs on cpu or cuda")
    if not torch.cuda.is_available():
        raise UsageError(f"{flag} {device}: no CUDA device here")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise UsageError(f"{flag} {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
