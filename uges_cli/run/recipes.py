"""Recipes: one TOML file per experiment, validated against the commands' own configs.

A recipe fully specifies a pipeline (collect -> mix -> train for each sampler and
seed -> eval -> report). Every section is checked against the dataclass of the
command it configures, so a key is accepted exactly when the command has that
option: an unknown key or a value of the wrong type is a one-line error naming
the key (``recipes/x.toml: unknown key train.stpes``). Schema::

    [recipe]                 name (default: the file's stem), description, reproduces
    [env]                    id (default uges/Monolith-v0); options = {obs = "state", ...}
    [collect.<name>]         one table per dataset, named by its key: the options of
                             CollectConfig (policy, episodes | successful, max_episodes,
                             seed, success_return, author); env comes from [env]
    [mix]                    MixConfig (soa, expert: names of [collect] datasets; ratio,
                             expert_trajectories = [K, ...] for a sweep, soa_trajectories,
                             include_unsuccessful, seed, name) plus per_seed = true: one
                             mix per training seed s, drawn with seed mix.seed + s and named
                             <name>-s<s>[-e<K>], trained on by that seed only
    [train]                  TrainConfig (steps, n_critics, n_quantiles, threshold, ...)
                             plus the matrix: samplers = [...], seeds = [...] and
                             optionally datasets = [...] (default: every [mix] output)
    [train.sweep]            option = [values, ...]: the grid once per combination
    [train.bc]               options of the behaviour-cloning cells (bc-<sampler>) only,
                             over [train]'s (steps = 5000: BC plateaus later than CQL peaks)
    [eval]                   episodes (final evaluation of each training run), video (GIFs)
    [report]                 ReportOptions (metric, target, match, tolerance, equivalence_margin, primary, ...)

``--set key.path=value`` overrides a value before validation (``--set
train.steps=2000``, ``--set train.seeds=[0,1,2]``, ``--set mix.ratio=3:1``); the
value is read as a TOML value, and as a plain string when it is not one.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

from uges_cli.config import CollectConfig, MixConfig, ReportOptions, TrainConfig
from uges_cli.config.collect import MONOLITH_ID
from uges_cli.config.schema import (
    MAX_CELLS,
    MAX_EVAL_EPISODES,
    MAX_LIST,
    MAX_SEED,
    apply_overrides,
    check_bounds,
    check_table,
    describe,
    option,
    parse_value,
)
from uges_cli.config.train import BC_IGNORES, NO_ENSEMBLE, reads_option, sampler_entry, variant_part
from uges_cli.errors import UgesError, UsageError
from uges_cli.storage.names import check_name

#: The recipe ``uges demo`` runs, shipped inside the package.
DEMO_RECIPE = "demo.toml"
SECTIONS = ("recipe", "env", "collect", "mix", "train", "eval", "report")


@dataclass
class RecipeInfo:
    """``[recipe]``: what the experiment is.

    Attributes:
        name: the recipe's name (default run directory ``runs/<name>``).
        description: one paragraph.
        reproduces: which part of the paper it reproduces.
    """

    name: str = ""
    description: str = ""
    reproduces: str = ""


@dataclass
class EnvSection:
    """``[env]``: the env every dataset is collected in.

    Attributes:
        id: Gymnasium env id.
        options: keyword arguments of the env (Monolith: ``obs``, ``image_size``).
    """

    id: str = MONOLITH_ID
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class EvalSection:
    """``[eval]``: the final evaluation of each training run.

    Attributes:
        episodes: online episodes per training run (``RUN/eval/<name>.json``).
        video: also write one episode of each as ``RUN/eval/<name>.gif``.
    """

    episodes: int = option(20, flag="eval.episodes", help="Online episodes of each final evaluation.", positive=True,
                           maximum=MAX_EVAL_EPISODES)
    video: bool = option(False, help="Also write one episode of each as a GIF.")


@dataclass
class TrainMatrix:
    """The train matrix inside ``[train]``: one training run per dataset x sampler x seed.

    Attributes:
        samplers: ``naive``, ``uges``, ``soa-only``, ``expert-only``, ``ratio``, ...; ``bc-<sampler>``
            (e.g. ``bc-soa-only``) trains behaviour cloning on what that sampler draws.
        seeds: training seeds.
        datasets: datasets to train on; default every ``[mix]`` output.
    """

    samplers: list[str] = option(factory=list, flag="train.samplers", max_items=MAX_LIST)
    seeds: list[int] = option(factory=list, flag="train.seeds", minimum=0, maximum=MAX_SEED, max_items=MAX_LIST)
    datasets: list[str] = option(factory=list, flag="train.datasets", max_items=MAX_LIST)


def _parse_sweep(table: Any, source: str) -> dict[str, list[Any]]:
    """``[train.sweep]``: each key a train option (not one ``uges run`` sets), each value a non-empty list of
    distinct values of that option's type.

    Raises:
        UsageError: one line naming the key and what is wrong.
    """
    if not isinstance(table, dict):
        raise UsageError(f"{source}: train.sweep must be a table of option = [values], got {describe(table)}")
    out: dict[str, list[Any]] = {}
    for key, values in table.items():
        if not isinstance(values, list) or not values:
            raise UsageError(f"{source}: train.sweep.{key} must be a non-empty list of values, got {describe(values)}")
        if len(values) > MAX_LIST:
            raise UsageError(f"{source}: train.sweep.{key} has {len(values):,} values; at most {MAX_LIST:,}")
        checked = [check_table({key: v}, TrainConfig, "train.sweep", source,
                               exclude=TRAIN_MANAGED + ("variant",))[key] for v in values]
        if len({json.dumps(v) for v in checked}) != len(checked):
            raise UsageError(f"{source}: train.sweep.{key} has repeated values: {values}")
        out[key] = checked
    return out


def _parse_learner_options(table: Any, algo: str, sweep: dict[str, list[Any]], source: str) -> dict[str, Any]:
    """``[train.<algo>]`` (``[train.bc]``): train options that only that learner's cells take, over ``[train]``'s.

    The other cells of the grid keep ``[train]``'s values, so the table holds what one learner needs
    of its own (behaviour cloning's length of training, its learning rate).

    Raises:
        UsageError: one line naming the key: not a table, an option the learner does not read, or
            one that ``[train.sweep]`` also sets.
    """
    where = f"train.{algo}"
    if not isinstance(table, dict):
        raise UsageError(f"{source}: {where} must be a table of option = value, got {describe(table)}")
    kw = check_table(table, TrainConfig, where, source, exclude=TRAIN_MANAGED + ("variant", "algo"))
    for key in kw:
        if key in BC_IGNORES:
            raise UsageError(f"{source}: {where}.{key}: {algo} cells do not read {key}")
        if key in sweep:
            raise UsageError(f"{source}: {where}.{key} is also swept in train.sweep; set it in one of them")
    return kw


#: Keys a recipe may not set: the table key names the dataset, and ``uges run`` decides the rest.
COLLECT_MANAGED = ("env", "env_options", "name", "force")
MIX_MANAGED = ("force",)
TRAIN_MANAGED = ("dataset", "sampler", "seed", "name", "resume", "force")
#: What ``--set`` and this module's callers may import from here.
__all__ = ["Recipe", "load_recipe", "loads_recipe", "demo_recipe", "parse_recipe", "apply_overrides", "parse_value"]


# --------------------------------------------------------------------------- the recipe


@dataclass
class Recipe:
    """A validated recipe (see the module docstring for the schema)."""

    info: RecipeInfo
    env: EnvSection
    collect: dict[str, CollectConfig]
    mix: MixConfig | None
    train: dict[str, Any]
    matrix: TrainMatrix
    eval: EvalSection
    report: ReportOptions
    source: str
    data: dict[str, Any]
    #: ``mix.per_seed``: each training seed draws its own mix (see :meth:`mix_configs`).
    mix_per_seed: bool = False
    #: ``[train.sweep]``: option -> values; the grid repeats for every combination, each cell tagged
    #: with its values (``TrainConfig.variant``: ``alpha0.1-lr0.0003``).
    sweep: dict[str, list[Any]] = field(default_factory=dict)
    #: ``[train.<algo>]``: learner -> the options its cells take over ``train`` (``{"bc": {"steps": 5000}}``).
    learner_options: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.info.name

    def mix_configs(self) -> list[MixConfig]:
        """One mix config per output dataset (a sweep's values one by one, each named ``<name>-e<K>``).

        Each output is selected exactly as the sweep would select it (the choice
        of episodes depends on the seed and the counts only), so a run killed in
        the middle of a sweep redoes only the missing datasets.
        """
        if self.mix is None:
            return []
        return [cfg for _, by_seed in self._mix_grid() for cfg in by_seed.values()]

    def _mix_grid(self) -> list[tuple[int | None, dict[int | None, MixConfig]]]:
        """``[(K, {training seed or None: its mix config})]``, one entry per swept expert amount.

        With ``per_seed`` the mix of training seed ``s`` is drawn with seed
        ``mix.seed + s`` (so the seeds' intervals include the variance of the data),
        named ``<name>-s<s>`` (a sweep appends ``-e<K>``); without, one mix serves every seed.
        """
        m = self.mix
        seeds = list(self.matrix.seeds) if self.mix_per_seed else [None]
        sweep = len(m.expert_trajectories) > 1
        grid = []
        for k in (m.expert_trajectories if sweep else [None]):
            by_seed = {}
            for s in seeds:
                base = m if s is None else MixConfig(**{**asdict(m), "seed": m.seed + s, "name": f"{m.name}-s{s}"})
                if sweep:
                    base = MixConfig(**{**asdict(base), "expert_trajectories": [k],
                                        "name": base.output_names()[m.expert_trajectories.index(k)]})
                by_seed[s] = base
            grid.append((k, by_seed))
        return grid

    def dataset_names(self) -> list[str]:
        """Datasets the recipe trains on, in order."""
        if self.matrix.datasets:
            return list(self.matrix.datasets)
        return [m.name for m in self.mix_configs()]

    def train_configs(self) -> list[TrainConfig]:
        """The train matrix: one config per dataset x sampler x seed (per-seed mixes: that seed's only)."""
        if self.mix_per_seed and not self.matrix.datasets:
            pairs = [[(by_seed[s].name, s) for s in self.matrix.seeds] for _, by_seed in self._mix_grid()]
        else:
            pairs = [[(ds, s) for s in self.matrix.seeds] for ds in self.dataset_names()]
        out, seen = [], set()
        for values in self.sweep_points():
            for group in pairs:
                for entry in self.matrix.samplers:
                    sets, tag = sampler_entry(entry)  # bc-<sampler>, ratio:<share>, or a sampler
                    # A swept option this learner and sampler do not read leaves the run as it is:
                    # it is neither in the variant nor trained twice.
                    read = {k: v for k, v in values.items() if reads_option(sets.get("algo"), sets["sampler"], k)}
                    variant = "-".join([variant_part(k, v) for k, v in read.items()] + ([tag] if tag else [])) or None
                    for ds, seed in group:
                        own = self.learner_options.get(sets.get("algo"), {})
                        cfg = TrainConfig(**{**self.train, **own, **read, **sets, "variant": variant, "dataset": ds,
                                             "seed": seed})
                        if cfg.run_name(ds) not in seen:
                            seen.add(cfg.run_name(ds))
                            out.append(cfg)
        return out

    def sweep_points(self) -> list[dict[str, Any]]:
        """Every combination of ``[train.sweep]``'s values, in order (one empty point without a sweep)."""
        keys = list(self.sweep)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(self.sweep[k] for k in keys))]

    def resolved(self) -> dict[str, Any]:
        """The recipe after overrides and defaults, as plain data (saved in the run directory)."""
        return {
            "recipe": asdict(self.info),
            "source": self.source,
            "env": asdict(self.env),
            "collect": {k: asdict(v) for k, v in self.collect.items()},
            "mix": {**asdict(self.mix), "per_seed": self.mix_per_seed} if self.mix else None,
            "train": {**asdict(TrainConfig(**self.train)), **asdict(self.matrix),
                      **({"sweep": self.sweep} if self.sweep else {}), **self.learner_options},
            "eval": asdict(self.eval),
            "report": asdict(self.report),
        }


def _prefixed(source: str, where: str, fn) -> Any:
    try:
        return fn()
    except UsageError as exc:
        raise UsageError(f"{source} [{where}]: {exc}") from None


def parse_recipe(data: dict[str, Any], source: str, default_name: str = "recipe") -> Recipe:
    """Validate a parsed recipe (see the module docstring).

    Raises:
        UsageError: unknown sections or keys, wrong types, inconsistent values.
    """
    for section in data:
        if section not in SECTIONS:
            raise UsageError(f"{source}: unknown section [{section}] (known: {', '.join(SECTIONS)})")
    info = RecipeInfo(**check_table(data.get("recipe", {}), RecipeInfo, "recipe", source))
    info.name = info.name or default_name
    check_name(info.name, f"{source}: recipe name")  # it names the run folder, runs/<name>
    env = EnvSection(**check_table(data.get("env", {}), EnvSection, "env", source))

    collect_tables = data.get("collect", {})
    if not isinstance(collect_tables, dict):
        raise UsageError(f"{source}: collect must hold one table per dataset ([collect.<name>])")
    collect = {}
    for name, table in collect_tables.items():
        where = f"collect.{name}"
        kw = check_table(table, CollectConfig, where, source, exclude=COLLECT_MANAGED)
        cfg = CollectConfig(**{**kw, "env": env.id, "env_options": dict(env.options), "name": name})
        _prefixed(source, where, cfg.validate)
        # The env is made (and closed): an id that does not exist, options it does not take, a
        # policy it has not are refused here, before `uges run` writes anything (recipe.json included).
        _prefixed(source, where, cfg.check_env)
        collect[name] = cfg

    mix = None
    per_seed = False
    if "mix" in data:
        kw = check_table(data["mix"], MixConfig, "mix", source, exclude=MIX_MANAGED, extra={"per_seed": bool})
        per_seed = kw.pop("per_seed", False)
        for side in ("soa", "expert"):
            if side not in kw:
                raise UsageError(f"{source}: mix.{side} is missing (the name of a [collect] dataset)")
            if kw[side] not in collect:
                raise UsageError(f"{source}: mix.{side} = {kw[side]!r} is not a [collect] dataset "
                                 f"(the recipe collects: {', '.join(collect) or 'none'})")
        mix = MixConfig(**kw)
        _prefixed(source, "mix", mix.validate)
        if mix.name in collect:
            raise UsageError(f"{source}: mix.name = {mix.name!r} is also a [collect] dataset")

    matrix_hints = {"samplers": list[str], "seeds": list[int], "datasets": list[str], "sweep": dict,
                    **{algo: dict for algo in NO_ENSEMBLE}}
    kw = check_table(data.get("train", {}), TrainConfig, "train", source, exclude=TRAIN_MANAGED + ("variant",),
                     extra=matrix_hints)
    sweep = _parse_sweep(kw.pop("sweep", {}), source)
    learner_options = {algo: _parse_learner_options(kw.pop(algo), algo, sweep, source)
                       for algo in NO_ENSEMBLE if algo in kw}
    matrix = TrainMatrix(**{k: kw.pop(k) for k in list(kw) if k in matrix_hints})
    _prefixed(source, "train", lambda: check_bounds(matrix))
    for key in ("samplers", "seeds"):
        if not getattr(matrix, key):
            raise UsageError(f"{source}: train.{key} is missing or empty (the train matrix is samplers x seeds)")
        vals = getattr(matrix, key)
        if len(set(vals)) != len(vals):
            raise UsageError(f"{source}: train.{key} has repeated values: {vals}")
    recipe = Recipe(info, env, collect, mix, kw, matrix, EvalSection(), ReportOptions(), source, data, per_seed,
                    sweep, learner_options)
    if per_seed and matrix.datasets:
        raise UsageError(f"{source}: mix.per_seed draws one mix per training seed; it cannot be combined "
                         f"with train.datasets")
    for mcfg in recipe.mix_configs():
        _prefixed(source, "mix", mcfg.validate)
    made = [m.name for m in recipe.mix_configs()] + list(collect)
    for ds in matrix.datasets:
        if ds not in made:
            raise UsageError(f"{source}: train.datasets: {ds!r} is not made by the recipe (it makes: {', '.join(made)})")
    if not recipe.dataset_names():
        raise UsageError(f"{source}: nothing to train on: add a [mix] section or train.datasets")
    cells = len(recipe.dataset_names()) * len(matrix.samplers) * len(matrix.seeds) * len(recipe.sweep_points())
    if cells > MAX_CELLS:  # (counted before a sweep's duplicates are dropped: the grid as written)
        raise UsageError(f"{source}: the train matrix has {cells:,} cells (datasets x samplers x seeds x sweep); at most "
                         f"{MAX_CELLS:,} fit in one run directory")
    for cfg in recipe.train_configs():
        _prefixed(source, "train", cfg.validate)
    from uges_cli.run.graph import waves

    _prefixed(source, "train", lambda: waves(recipe.train_configs()))  # matched controls have their run

    recipe.eval = EvalSection(**check_table(data.get("eval", {}), EvalSection, "eval", source))
    if recipe.eval.episodes <= 0:
        raise UsageError(f"{source}: eval.episodes must be a positive number, got {recipe.eval.episodes}")
    _prefixed(source, "eval", lambda: check_bounds(recipe.eval))
    recipe.report = ReportOptions(**check_table(data.get("report", {}), ReportOptions, "report", source))
    _prefixed(source, "report", recipe.report.validate)
    return recipe


def load_recipe(path: Path | str, overrides: list[str] | None = None) -> Recipe:
    """Read, override and validate the recipe at ``path``: TOML, or JSON when it ends in ``.json``.

    Raises:
        UsageError: missing, empty, binary or not UTF-8, not valid TOML/JSON, not a table
            (one line naming the file, :func:`uges_cli.config.schema.read_table_file`),
            or anything :func:`parse_recipe` rejects.
    """
    from uges_cli.config.schema import read_table_file

    path = Path(path)
    data = read_table_file(path, "recipe")
    data = apply_overrides(data, overrides or [], str(path))
    return parse_recipe(data, str(path), path.stem)


def loads_recipe(text: str, source: str, default_name: str = "recipe", overrides: list[str] | None = None) -> Recipe:
    """Parse, override and validate recipe text (``source`` names it in messages)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{source}: not valid TOML ({exc})") from None
    data = apply_overrides(data, overrides or [], source)
    return parse_recipe(data, source, default_name)


def demo_recipe(overrides: list[str] | None = None) -> Recipe:
    """The recipe embedded in the package for ``uges demo``."""
    try:
        text = resources.files("uges_cli").joinpath("recipes_data", DEMO_RECIPE).read_text()
    except (FileNotFoundError, OSError) as exc:
        raise UgesError(f"the embedded demo recipe is missing from the installed package ({exc})") from None
    return loads_recipe(text, f"<embedded {DEMO_RECIPE}>", "demo", overrides)
