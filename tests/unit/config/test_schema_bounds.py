"""Bounds declared once, checked everywhere (issue 29, classes 2 and 3).

Class 2: every count and size (an integer option, or a list of integers) declares an
upper bound a real machine can hold, and a value above it is refused at the door, on
the command line (tests/cli/test_option_bounds_cli.py) and in a recipe (here).
Class 3: one policy, every option's value is checked whatever sampler, rule or
policy is chosen (``--threshold-scale -1`` with the default rule is refused).
The cases are generated from the declarations, so a new option is covered as it is added.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from option_cases import bounded, counts, number_kind

from uges_cli.config import (
    CollectCommand,
    CollectConfig,
    EvalConfig,
    ExportConfig,
    ExportDatasetConfig,
    MixConfig,
    ReportOptions,
    TrainConfig,
)
from uges_cli.config.schema import flag_of, meta_of
from uges_cli.errors import UsageError
from uges_cli.run.recipes import COLLECT_MANAGED, MIX_MANAGED, TRAIN_MANAGED, EvalSection, TrainMatrix, load_recipe
from uges_cli.sampling import SAMPLERS as ALL_SAMPLERS

SMOKE = Path(__file__).resolve().parents[3] / "recipes" / "smoke.toml"
CLASSES = [CollectConfig, CollectCommand, MixConfig, TrainConfig, EvalConfig, ReportOptions, ExportConfig,
           ExportDatasetConfig, EvalSection, TrainMatrix]
HUGE = 10**12


@pytest.mark.parametrize("cls, f", [pytest.param(c, f, id=f"{c.__name__}.{f.name}") for c in CLASSES for f in counts(c)])
def test_every_count_declares_an_upper_bound(cls, f):
    m = meta_of(f)
    assert getattr(m, "maximum", None) is not None or (m.interval is not None and m.interval[1] < HUGE), \
        f"{cls.__name__}.{f.name} is a count without an upper bound: declare maximum= (uges_cli.config.schema)"
    if number_kind(cls, f) == "list" and f.name not in ("seeds",):
        assert getattr(m, "max_items", None) is not None, f"{cls.__name__}.{f.name}: declare max_items="


# --------------------------------------------------------------------------- class 3: whatever the sampler or rule

SAMPLERS = list(ALL_SAMPLERS)  # every sampler, those added later included
RULES = ["detrended", "quantile", "calibrated", "running-mean", "16"]


@pytest.mark.parametrize("f, bad", [pytest.param(f, b, id=f.name) for f, b in bounded(TrainConfig)])
def test_a_train_option_out_of_range_is_refused_with_every_sampler_and_rule(f, bad):
    for sampler in SAMPLERS:
        for rule in RULES:
            kw = {"sampler": sampler, "threshold": rule, f.name: bad}
            with pytest.raises(UsageError, match=flag_of(f)):
                TrainConfig(**kw).validate()


def test_threshold_scale_is_checked_with_the_default_rule():
    """The example of the issue: --threshold-scale is read by running-mean only, checked with all."""
    assert TrainConfig().threshold == "detrended"
    with pytest.raises(UsageError, match="--threshold-scale must be a positive number"):
        TrainConfig(threshold_scale=-1).validate()


POLICIES = ["random", "scripted", "human-model", "soa", "expert", "human"]


@pytest.mark.parametrize("f, bad", [pytest.param(f, b, id=f.name) for f, b in bounded(CollectConfig)])
def test_a_collect_option_out_of_range_is_refused_with_every_policy(f, bad):
    for policy in POLICIES:
        kw = {"policy": policy, "episodes": 1, f.name: bad}
        if f.name == "successful":
            kw.pop("episodes")
        with pytest.raises(UsageError, match=flag_of(f)):
            CollectConfig(**kw).validate()


@pytest.mark.parametrize("cls, f, bad", [pytest.param(c, f, b, id=f"{c.__name__}.{f.name}")
                                         for c in (MixConfig, ReportOptions, EvalConfig, ExportConfig)
                                         for f, b in bounded(c)])
def test_an_option_out_of_range_is_refused(cls, f, bad):
    required = {MixConfig: {"soa": "a", "expert": "b"}, EvalConfig: {"target": "x"}, ExportConfig: {"target": "x"}}
    with pytest.raises(UsageError, match=flag_of(f)):
        cls(**{**required.get(cls, {}), f.name: bad}).validate()


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_a_float_option_must_be_finite_whatever_reads_it(value):
    for name in ("threshold_scale", "alpha_threshold", "rw_temperature", "gamma"):
        with pytest.raises(UsageError, match="finite|positive|must be in"):
            TrainConfig(sampler="naive", **{name: value}).validate()
    with pytest.raises(UsageError, match="--success-return must be a finite number"):
        CollectConfig(episodes=1, success_return=value).validate()


# --------------------------------------------------------------------------- recipes: the same bounds

def recipe_cases():
    """(section key path, field) for every number a recipe section may set, with its bad values."""
    sections = [("collect.soa", CollectConfig, COLLECT_MANAGED), ("mix", MixConfig, MIX_MANAGED),
                ("train", TrainConfig, TRAIN_MANAGED), ("eval", EvalSection, ()), ("report", ReportOptions, ()),
                ("train", TrainMatrix, ())]
    out = []
    for where, cls, managed in sections:
        for f in counts(cls):
            if f.name not in managed:
                kind = number_kind(cls, f)
                out.append(pytest.param(f"{where}.{f.name}", f, f"[{HUGE}]" if kind == "list" else str(HUGE),
                                        id=f"huge-{where}.{f.name}"))
        for f, bad in bounded(cls):
            if f.name not in managed:
                out.append(pytest.param(f"{where}.{f.name}", f, str(bad).replace("'", '"'), id=f"bad-{where}.{f.name}"))
    return out


@pytest.mark.parametrize("key, f, value", recipe_cases())
def test_a_recipe_value_out_of_range_is_refused_before_anything_runs(key, f, value):
    # samplers = naive only: the UGES options are not read by the recipe's runs, and still checked
    with pytest.raises(UsageError) as exc:
        load_recipe(SMOKE, [f"{key}={value}", "train.samplers=[\"naive\"]"] if not key.endswith("samplers")
                    else [f"{key}={value}"])
    msg = str(exc.value)
    assert flag_of(f) in msg or f.name in msg, msg
    assert "\n" not in msg
