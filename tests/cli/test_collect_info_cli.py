"""`uges collect` and `uges info` through typer's CliRunner, including bad input."""

import json

import minari
import pytest
from typer.testing import CliRunner

from uges_cli import __version__
from uges_cli.cli import app
from uges_cli.data.minari_read import open_dataset

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_version_and_help():
    r = run("--version")
    assert r.exit_code == 0 and __version__ in r.stdout
    r = run("--help")
    assert r.exit_code == 0 and "collect" in r.stdout and "info" in r.stdout
    r = run("collect", "--help")
    assert r.exit_code == 0 and "--successful" in r.stdout


def test_collect_then_info(tmp_path, monkeypatch):
    rd = tmp_path / "run"
    r = run("collect", "--policy", "scripted", "--episodes", "6", "--seed", "3", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    path = r.stdout.strip().splitlines()[-1]
    assert path.endswith("datasets/scripted-v0")
    ds = open_dataset(path)
    assert ds.total_episodes == 6 and ds.metadata["algorithm_name"] == "scripted"
    assert ds.uges["source_policy"] == "scripted" and ds.uges["seed"] == 3
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(rd / "datasets"))
    assert minari.load_dataset("scripted-v0").total_episodes == 6

    r = run("info", rd)
    assert r.exit_code == 0 and "scripted-v0" in r.stdout
    r = run("info", "scripted", "--run-dir", rd, "--json")
    assert r.exit_code == 0
    summary = json.loads(r.stdout)
    assert summary["stats"]["episodes"] == 6 and summary["env_id"] == "uges/Monolith-v0"
    manifest = json.loads((rd / "manifest.json").read_text())
    entry = manifest["entries"][-1]
    assert entry["command"] == "collect" and entry["config"]["seed"] == 3
    assert entry["outputs"]["content_hash"] == ds.content_hash
    assert "torch" in entry["versions"] and "gymnasium" in entry["versions"]


def test_same_seed_same_dataset(tmp_path):
    a = run("collect", "--policy", "random", "--episodes", "4", "--seed", "1", "--run-dir", tmp_path / "a")
    b = run("collect", "--policy", "random", "--episodes", "4", "--seed", "1", "--run-dir", tmp_path / "b")
    c = run("collect", "--policy", "random", "--episodes", "4", "--seed", "2", "--run-dir", tmp_path / "c")
    assert a.exit_code == b.exit_code == c.exit_code == 0
    h = [open_dataset(x.stdout.strip().splitlines()[-1]).content_hash for x in (a, b, c)]
    assert h[0] == h[1] != h[2]


def test_collect_until_successful_and_name(tmp_path):
    r = run("collect", "--policy", "random", "--successful", "3", "--name", "rnd", "--run-dir", tmp_path)
    assert r.exit_code == 0, r.output
    ds = open_dataset(tmp_path / "datasets" / "rnd-v0")
    assert ds.stats().successful == 3


def test_collect_depth_images(tmp_path):
    r = run("collect", "--policy", "scripted", "--episodes", "2", "--obs", "depth", "--image-size", "32",
            "--run-dir", tmp_path)
    assert r.exit_code == 0, r.output
    ds = open_dataset(tmp_path / "datasets" / "scripted-v0")
    ep = next(ds.iter_episodes())
    assert ep.observations.shape[1:] == (1, 32, 32) and ep.observations.dtype.name == "uint8"
    assert ds.env_spec.kwargs["obs"] == "depth"


@pytest.mark.parametrize(
    "args, code, message",
    [
        (["--env", "Nope-v9", "--episodes", "1"], 2, "unknown env"),
        (["--policy", "telepathy", "--episodes", "1"], 2, "unknown policy"),
        (["--episodes", "0"], 2, "positive"),
        (["--episodes", "-3"], 2, "positive"),
        ([], 2, "exactly one of"),
        (["--episodes", "1", "--successful", "1"], 2, "exactly one of"),
        (["--obs", "smell", "--episodes", "1"], 2, "obs"),
        (["--env", "HalfCheetah-v5", "--policy", "scripted", "--episodes", "1"], 2, "no scripted policy"),
        (["--name", "bad name", "--episodes", "1"], 2, "invalid dataset name"),  # typed wrong: 2
        (["--policy", "random", "--successful", "5", "--max-episodes", "2"], 1, "only"),
    ],
)
def test_bad_collect_input(tmp_path, args, code, message):
    r = run("collect", *args, "--run-dir", tmp_path / "run")
    assert r.exit_code == code, r.output
    assert message in r.output
    assert "Traceback" not in r.output
    assert r.output.strip().count("\n") <= 1 or "error:" in r.output
    assert not list((tmp_path / "run" / "datasets").glob("*")) if (tmp_path / "run" / "datasets").exists() else True


def test_existing_output_needs_force(tmp_path):
    assert run("collect", "--episodes", "2", "--run-dir", tmp_path).exit_code == 0
    before = open_dataset(tmp_path / "datasets" / "scripted-v0").content_hash
    r = run("collect", "--episodes", "3", "--seed", "9", "--run-dir", tmp_path)
    assert r.exit_code == 1 and "already exists" in r.output
    assert open_dataset(tmp_path / "datasets" / "scripted-v0").content_hash == before
    r = run("collect", "--episodes", "3", "--seed", "9", "--force", "--run-dir", tmp_path)
    assert r.exit_code == 0
    assert open_dataset(tmp_path / "datasets" / "scripted-v0").total_episodes == 3
    assert [p.name for p in (tmp_path / "datasets").iterdir()] == ["scripted-v0"]  # no temp leftovers


def test_info_bad_targets(tmp_path):
    r = run("info", tmp_path / "missing")
    assert r.exit_code == 1 and "no dataset" in r.output
    (tmp_path / "plain").mkdir()
    r = run("info", tmp_path / "plain")
    assert r.exit_code == 1 and "neither a run directory nor a Minari dataset" in r.output
    assert run("collect", "--episodes", "1", "--run-dir", tmp_path / "r").exit_code == 0
    (tmp_path / "r" / "datasets" / "scripted-v0" / "data" / "main_data.hdf5").write_bytes(b"garbage")
    r = run("info", tmp_path / "r" / "datasets" / "scripted-v0")
    assert r.exit_code == 1 and "not a readable Minari dataset" in r.output and "Traceback" not in r.output


def test_namespaced_dataset_names(tmp_path):
    """`--name monolith/expert`: Minari's namespaces; the dataset is datasets/monolith/expert-v0, found by that name."""
    rd = tmp_path / "run"
    for name, episodes, seed in (("monolith/expert", 3, 0), ("monolith/soa", 6, 1)):
        r = CliRunner().invoke(app, ["collect", "--policy", "scripted", "--episodes", str(episodes), "--seed", str(seed),
                                     "--name", name, "--run-dir", str(rd)])
        assert r.exit_code == 0, r.output
    assert open_dataset(rd / "datasets" / "monolith" / "expert-v0").dataset_id == "monolith/expert-v0"
    r = CliRunner().invoke(app, ["info", "monolith/expert", "--run-dir", str(rd)])
    assert r.exit_code == 0 and "monolith/expert-v0" in r.output
    r = CliRunner().invoke(app, ["mix", "--soa", "monolith/soa", "--expert", "monolith/expert", "--ratio", "2:1",
                                 "--name", "monolith/mix", "--run-dir", str(rd)])
    assert r.exit_code == 0, r.output
    assert open_dataset(rd / "datasets" / "monolith" / "mix-v0").dataset_id == "monolith/mix-v0"
    r = CliRunner().invoke(app, ["train", "--dataset", "monolith/mix", "--steps", "5", "--eval-every", "0",
                                 "--critics", "2", "--quantiles", "8", "--hidden", "16", "--batch-size", "8",
                                 "--run-dir", str(rd)])
    assert r.exit_code == 0, r.output
    assert (rd / "train" / "monolith-mix-uges-s0" / "last.pt").is_file()
    for bad in ("../x", "a//b", "monolith/.x", "monolith/"):  # each part is checked; nothing written outside
        r = CliRunner().invoke(app, ["collect", "--policy", "scripted", "--episodes", "1", "--name", bad,
                                     "--run-dir", str(rd)])
        assert r.exit_code == 2 and "invalid dataset name" in r.output, (bad, r.output)
    assert sorted(p.name for p in (rd / "datasets").iterdir()) == ["monolith"]
