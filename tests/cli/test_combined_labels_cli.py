"""``minari combine`` on uges mixes: ``uges info`` and ``uges train --sampler uges`` without re-import."""

import json

import minari
import pytest
from typer.testing import CliRunner

import uges_cli.data.dataset_facts as dataset_facts
from uges_cli.cli import app

TINY = ["--steps", "20", "--critics", "2", "--quantiles", "4", "--hidden", "8", "--batch-size", "8",
        "--target-update", "10", "--eval-every", "0", "--eval-episodes", "1", "--log-every", "10",
        "--checkpoint-every", "20", "--threads", "1"]


def uges(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def combined_mixes(run, monkeypatch):
    """Two real mixes of collected data, combined by Minari into the run's datasets folder."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(run / "datasets"))  # the run's datasets are a Minari root
    for args in (["collect", "--policy", "random", "--successful", "3", "--seed", "1", "--name", "soa"],
                 ["collect", "--policy", "scripted", "--successful", "2", "--seed", "2", "--name", "expert"],
                 ["mix", "--soa", "soa", "--expert", "expert", "--ratio", "2:1", "--include-unsuccessful"],
                 ["mix", "--soa", "soa", "--expert", "expert", "--ratio", "1:1", "--seed", "3", "--name", "mixb"]):
        r = uges(*args, "--run-dir", run)
        assert r.exit_code == 0, r.output
    minari.combine_datasets([minari.load_dataset("mix-v0"), minari.load_dataset("mixb-v0")], "comb-v0")


def test_a_combined_mix_keeps_its_sources_and_trains_with_the_uges_sampler(tmp_path, monkeypatch):
    run = tmp_path / "run"
    combined_mixes(run, monkeypatch)
    parts = [json.loads(uges("info", run / "datasets" / n, "--json").stdout) for n in ("mix-v0", "mixb-v0")]
    r = uges("info", "comb-v0", "--run-dir", run, "--json")
    assert r.exit_code == 0, r.output
    got = json.loads(r.stdout)
    assert got["combined_from"] == ["mix-v0", "mixb-v0"] and got["labels_hint"] is None
    for source in ("random", "scripted"):  # not `unknown`
        assert got["stats"]["sources"][source]["episodes"] == sum(p["stats"]["sources"][source]["episodes"]
                                                                  for p in parts)
    r = uges("train", "--dataset", "comb-v0", "--sampler", "uges", *TINY, "--run-dir", run)
    assert r.exit_code == 0, r.output
    assert (run / "train" / "comb-uges-s0" / "last.pt").is_file()


@pytest.mark.parametrize("sampler", ["uges", "expert-only"])
def test_a_combine_of_older_mixes_gets_a_one_line_relabel_hint(tmp_path, monkeypatch, sampler):
    monkeypatch.setattr(dataset_facts, "label_infos", lambda ep: {})  # uges before the labels went to infos
    run = tmp_path / "run"
    combined_mixes(run, monkeypatch)
    r = uges("train", "--dataset", "comb-v0", "--sampler", sampler, *TINY, "--run-dir", run)
    assert r.exit_code == 2 and r.stdout == ""
    line, = r.stderr.strip().splitlines()
    assert line.startswith(f"error: --sampler {sampler} needs ") and "`minari combine` made comb-v0 from " \
        "mix-v0, mixb-v0" in line and "`uges mix` for a mix" in line, line
    r = uges("info", "comb-v0", "--run-dir", run, "--json")
    assert json.loads(r.stdout)["labels_hint"].startswith("13 of 13 episodes have no source or role")
