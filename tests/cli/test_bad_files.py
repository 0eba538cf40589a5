"""Files of the right name and the wrong shape (issue 29, class 1).

Every file uges reads is damaged in turn, in a copy of one complete smoke run
(``smoke_run_dir``): valid JSON of the wrong type (a list, a number), binary bytes,
an empty file (and, for the binary formats, a well-formed file of the wrong shape).
Each command that reads it must end with one ``error:`` line naming the file and a
non-zero exit code: no traceback, no "unexpected XxxError", and nothing written.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from uges_cli.cli import app

SMOKE = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
runner = CliRunner()

#: The damages every file gets: (id, bytes).
DAMAGES = [
    ("json-list", b"[1, 2, 3]\n"),
    ("json-number", b"42\n"),
    ("json-string", b'"a string"\n'),
    ("binary", b"\xff\xfe\x00garbage"),
    ("empty", b""),
]
NAIVE = "train/mix-e1-naive-s0"
UGES = "train/mix-e1-uges-s0"
MIX = "datasets/mix-e1-v0"

#: file kind -> (its path in the run, the commands that read it). A command is a function of
#: (run directory, a scratch folder) that returns its arguments.
READERS = {
    "dataset metadata": (f"{MIX}/data/metadata.json", {
        "info dataset": lambda run, tmp: ["info", run / MIX],
        "info run": lambda run, tmp: ["info", run],
        "collect --import": lambda run, tmp: ["collect", "--import", run / MIX, "--label", "soa",
                                              "--run-dir", tmp / "other"],
        "report": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
        "train": lambda run, tmp: ["train", "--dataset", "mix-e1", "--name", "fresh", "--steps", "2",
                                   "--run-dir", run],
        "eval": lambda run, tmp: ["eval", run / NAIVE, "--episodes", "1", "--out", tmp / "e.json"],
        "run": lambda run, tmp: ["run", SMOKE, "--run-dir", run],
    }),
    "dataset file": (f"{MIX}/data/main_data.hdf5", {
        "info dataset": lambda run, tmp: ["info", run / MIX],
        "collect --import": lambda run, tmp: ["collect", "--import", run / MIX, "--label", "soa",
                                              "--run-dir", tmp / "other"],
        "train": lambda run, tmp: ["train", "--dataset", "mix-e1", "--name", "fresh", "--steps", "2",
                                   "--run-dir", run],
    }),
    "manifest": ("manifest.json", {
        "info run": lambda run, tmp: ["info", run],
        "collect": lambda run, tmp: ["collect", "--policy", "random", "--episodes", "1", "--name", "new",
                                     "--run-dir", run],
        "mix": lambda run, tmp: ["mix", "--soa", "soa", "--expert", "expert", "--name", "new", "--run-dir", run],
        "train --resume": lambda run, tmp: ["train", "--resume", run / NAIVE, "--steps", "140"],
        "eval": lambda run, tmp: ["eval", run / NAIVE, "--episodes", "1", "--force"],
        "run": lambda run, tmp: ["run", SMOKE, "--run-dir", run],
    }),
    "training config": (f"{NAIVE}/config.json", {
        "train --resume": lambda run, tmp: ["train", "--resume", run / NAIVE, "--steps", "140"],
        "report": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
        "run": lambda run, tmp: ["run", SMOKE, "--run-dir", run],
    }),
    "metrics log": (f"{NAIVE}/metrics.jsonl", {
        "train --resume": lambda run, tmp: ["train", "--resume", run / NAIVE, "--steps", "140"],
        "report": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
        "run": lambda run, tmp: ["run", SMOKE, "--run-dir", run],
    }),
    "decisions log": (f"{UGES}/decisions.npz", {
        "train --resume": lambda run, tmp: ["train", "--resume", run / UGES, "--steps", "140"],
        "report": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
        "train shuffled": lambda run, tmp: ["train", "--dataset", "mix-e1", "--sampler", "shuffled", "--steps",
                                            "120", "--run-dir", run],
        "train ratio match": lambda run, tmp: ["train", "--dataset", "mix-e1", "--sampler", "ratio",
                                               "--expert-ratio", "match:uges", "--steps", "120", "--run-dir", run],
    }),
    "checkpoint": (f"{NAIVE}/last.pt", {
        "eval": lambda run, tmp: ["eval", run / NAIVE, "--episodes", "1", "--out", tmp / "e.json"],
        "train --resume": lambda run, tmp: ["train", "--resume", run / NAIVE, "--steps", "140"],
        "export": lambda run, tmp: ["export", run / NAIVE, "--out", tmp / "policy.pt"],
        "run": lambda run, tmp: ["run", SMOKE, "--run-dir", run, "--set", "train.steps=140"],
    }),
    "evaluation result": ("eval/mix-e1-naive-s0.json", {
        "report": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
    }),
}

CASES = [pytest.param(kind, command, damage, id=f"{kind}-{command}-{damage}".replace(" ", "_"))
         for kind, (_, commands) in READERS.items() for command in commands for damage, _ in DAMAGES]


def _wrong_shape(path: Path) -> bytes | None:
    """A well-formed file of the right format holding the wrong thing (binary formats only)."""
    if path.suffix == ".pt":
        torch.save([1, 2, 3], path)  # a torch file, but a list
    elif path.suffix == ".npz":
        np.savez(path, step=np.array([["a", "b"]]), expert_share=np.zeros(3))  # no decisions log
    else:
        return None
    return path.read_bytes()


def _snapshot(root: Path) -> dict[str, str]:
    """Every file under ``root`` and its hash (to show nothing was written)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def error_line(result, name: str) -> str:
    """The one ``error:`` line of a failed command; it names the file ``name``."""
    out = result.output
    assert result.exit_code != 0, out
    assert "Traceback" not in out and "unexpected" not in out, out
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, out
    assert name in errors[0], errors[0]
    return errors[0]


@pytest.fixture
def run_copy(smoke_run_dir, tmp_path):
    """A private copy of the smoke run (the commands under test must not change the shared one)."""
    run = tmp_path / "run"
    shutil.copytree(smoke_run_dir, run)
    (tmp_path / "scratch").mkdir()
    return run, tmp_path / "scratch"


@pytest.mark.parametrize("kind, command, damage", CASES)
def test_a_damaged_file_is_one_line_naming_it(run_copy, kind, command, damage):
    run, scratch = run_copy
    rel, commands = READERS[kind]
    target = run / rel
    target.write_bytes(dict(DAMAGES)[damage])
    before = _snapshot(run)
    r = runner.invoke(app, [str(a) for a in commands[command](run, scratch)])
    error_line(r, target.name)
    assert _snapshot(run) == before  # nothing in the run was written or removed
    assert not any(scratch.iterdir())  # nor any output made elsewhere


BINARY = [pytest.param(kind, command, id=f"{kind}-{command}".replace(" ", "_"))
          for kind, (rel, commands) in READERS.items() if Path(rel).suffix in (".pt", ".npz") for command in commands]


@pytest.mark.parametrize("kind, command", BINARY)
def test_a_well_formed_file_of_the_wrong_shape_is_one_line_naming_it(run_copy, kind, command):
    run, scratch = run_copy
    rel, commands = READERS[kind]
    _wrong_shape(run / rel)
    before = _snapshot(run)
    r = runner.invoke(app, [str(a) for a in commands[command](run, scratch)])
    error_line(r, Path(rel).name)
    assert _snapshot(run) == before


# --------------------------------------------------------------------------- files the user hands uges

CONFIG_COMMANDS = {
    "train": lambda tmp: ["train", "--run-dir", tmp / "r"],
    "collect": lambda tmp: ["collect", "--run-dir", tmp / "r"],
    "mix": lambda tmp: ["mix", "--run-dir", tmp / "r"],
    "report": lambda tmp: ["report", tmp / "r"],
    "eval": lambda tmp: ["eval", tmp / "r"],
}


@pytest.mark.parametrize("suffix", [".json", ".toml"])
@pytest.mark.parametrize("command", list(CONFIG_COMMANDS))
@pytest.mark.parametrize("damage", [d for d, _ in DAMAGES])
def test_a_damaged_config_file_is_one_line_naming_it(tmp_path, command, damage, suffix):
    cfg = tmp_path / f"options{suffix}"
    cfg.write_bytes(dict(DAMAGES)[damage])
    r = runner.invoke(app, [str(a) for a in CONFIG_COMMANDS[command](tmp_path)] + ["--config", str(cfg)])
    error_line(r, cfg.name)
    assert not (tmp_path / "r").exists()


RECIPE_DAMAGES = DAMAGES + [
    ("toml-env-number", b"env = 3\n"),
    ("toml-train-list", b"train = [1, 2]\n"),
    ("toml-collect-string", b'collect = "soa"\n'),
    ("json-env-list", b'{"env": [1]}'),
]


@pytest.mark.parametrize("suffix", [".toml", ".json"])
@pytest.mark.parametrize("damage", [d for d, _ in RECIPE_DAMAGES])
def test_a_damaged_recipe_is_one_line_naming_it(tmp_path, damage, suffix):
    recipe = tmp_path / f"recipe{suffix}"
    recipe.write_bytes(dict(RECIPE_DAMAGES)[damage])
    r = runner.invoke(app, ["run", str(recipe), "--run-dir", str(tmp_path / "r")])
    error_line(r, recipe.name)
    assert not (tmp_path / "r").exists()


def test_a_json_recipe_is_read_as_json(tmp_path):
    """A recipe may be JSON (.json) as well as TOML: the same tables."""
    import json

    import tomllib

    data = tomllib.loads(SMOKE.read_text())
    data["env"] = {"id": "NoSuchEnv-v0"}  # refused after parsing: the JSON was read
    recipe = tmp_path / "smoke.json"
    recipe.write_text(json.dumps(data))
    r = runner.invoke(app, ["run", str(recipe), "--run-dir", str(tmp_path / "r")])
    assert "NoSuchEnv-v0" in error_line(r, "NoSuchEnv-v0")


@pytest.mark.parametrize("damage", [d for d, _ in DAMAGES] + ["torch-list", "torch-bad-fields"])
def test_a_damaged_agent_file_is_one_line_naming_it(tmp_path, damage):
    agent = tmp_path / "agent.pt"
    if damage == "torch-list":
        torch.save([1, 2, 3], agent)
    elif damage == "torch-bad-fields":
        from uges_cli.agents.qrdqn_agent import AGENT_FORMAT, AGENT_VERSION

        torch.save({"format": AGENT_FORMAT, "version": AGENT_VERSION, "learner_config": [1], "obs_shape": "x",
                    "n_actions": "many", "learner": {}}, agent)
    else:
        agent.write_bytes(dict(DAMAGES)[damage])
    r = runner.invoke(app, ["collect", "--policy", "soa", "--agent", str(agent), "--episodes", "1",
                            "--run-dir", str(tmp_path / "r")])
    error_line(r, agent.name)
    assert not (tmp_path / "r" / "datasets").exists()


@pytest.mark.parametrize("damage", [d for d, _ in DAMAGES])
def test_a_damaged_sac_agent_file_is_one_line_naming_it(tmp_path, damage):
    folder = tmp_path / "sac"
    folder.mkdir()
    (folder / "agent.json").write_bytes(dict(DAMAGES)[damage])
    r = runner.invoke(app, ["collect", "--env", "HalfCheetah-v5", "--policy", "expert", "--agent", str(folder),
                            "--episodes", "1", "--run-dir", str(tmp_path / "r")])
    error_line(r, "agent.json")
    assert not (tmp_path / "r" / "datasets").exists()


# --------------------------------------------------------------------------- a known key holding the wrong type

def _wrong_value(kinds) -> object:
    """A JSON value of none of the types ``kinds`` (a bool counts only where bool is allowed)."""
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    for v in (["x"], {"x": 1}, "x", 7.5, 3, True):
        ok = isinstance(v, kinds) and not (isinstance(v, bool) and bool not in kinds)
        if not ok and not (isinstance(v, int) and not isinstance(v, bool) and float in kinds):
            return v
    raise AssertionError(kinds)


def _declared(kind: str) -> dict:
    from dataclasses import fields

    from uges_cli.config.saved_runs import _json_types
    from uges_cli.config.train import TrainConfig
    from uges_cli.data.minari_read import METADATA_FIELDS
    from uges_cli.rollout.evaluation import EVAL_RESULT_FIELDS

    if kind == "dataset metadata":
        return METADATA_FIELDS
    if kind == "evaluation result":
        return EVAL_RESULT_FIELDS
    return {f.name: t for f in fields(TrainConfig) if (t := _json_types(f.type)) is not None}


FIELD_READERS = {
    "dataset metadata": lambda run, tmp: ["info", run / MIX],
    "training config": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
    "evaluation result": lambda run, tmp: ["report", run, "--out", tmp / "report", "--n-boot", "20"],
}
FIELD_CASES = [pytest.param(kind, key, id=f"{kind}-{key}".replace(" ", "_"))
               for kind in FIELD_READERS for key in _declared(kind)]


@pytest.mark.parametrize("kind, key", FIELD_CASES)
def test_a_known_key_of_the_wrong_type_is_one_line_naming_the_file_and_key(run_copy, kind, key):
    import json

    run, scratch = run_copy
    target = run / READERS[kind][0]
    data = json.loads(target.read_text())
    data[key] = _wrong_value(_declared(kind)[key])
    target.write_text(json.dumps(data))
    r = runner.invoke(app, [str(a) for a in FIELD_READERS[kind](run, scratch)])
    assert repr(key) in error_line(r, target.name)
    assert not any(scratch.iterdir())
