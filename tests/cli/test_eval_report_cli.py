"""``uges eval``, ``uges report``, ``uges run`` and ``uges demo`` through the command line.

A tiny real training run (seconds) gives the checkpoints; the report's numbers are
tested on synthetic logs in tests/unit/test_reporting.py, its figures in tests/unit/test_plots.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from uges_cli.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line_error(result) -> str:
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    return lines[0]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A run directory with one tiny training run (40 steps, checkpoints at 20 and 40)."""
    from uges_cli.commands.collect import CollectConfig, collect
    from uges_cli.commands.mix import MixConfig, mix
    from uges_cli.commands.train import TrainConfig, train
    from uges_cli.run.run_dir import RunDir

    run = RunDir(tmp_path_factory.mktemp("trained") / "run")
    collect(CollectConfig(policy="random", successful=2, seed=1, name="soa", env_options={"obs": "state"}), run)
    collect(CollectConfig(policy="scripted", successful=1, seed=2, name="expert", env_options={"obs": "state"}), run)
    mix(MixConfig(soa="soa", expert="expert", ratio="2:1", include_unsuccessful=True), run)
    train(TrainConfig(dataset="mix", sampler="naive", steps=40, n_critics=2, n_quantiles=4, hidden=[16],
                      eval_every=20, eval_episodes=2, checkpoint_every=20, log_every=10, target_update_interval=10),
          run)
    return run.path


@pytest.fixture
def run_copy(trained, tmp_path) -> Path:
    dest = tmp_path / "run"
    shutil.copytree(trained, dest)
    return dest


# --------------------------------------------------------------------------- eval


def test_eval_a_training_run(run_copy):
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 3)
    assert r.exit_code == 0, r.output
    out = Path(r.stdout.strip().splitlines()[-1])
    assert out == run_copy / "eval" / "mix-naive-s0.json"
    d = json.loads(out.read_text())
    assert d["step"] == 40 and d["episodes"] == 3 and d["env_id"] == "uges/Monolith-v0"
    assert len(d["returns"]) == 3 and 0 <= d["success_rate"] <= 1 and d["normalized_score"] is not None
    assert d["sampler"] == "naive" and d["length_mean"] > 0
    assert "evaluation, 3 episodes" in r.output
    entries = json.loads((run_copy / "manifest.json").read_text())["entries"]
    assert entries[-1]["command"] == "eval"
    # same episodes, same seeds: the same numbers
    again = invoke("eval", run_copy / "train" / "mix-naive-s0" / "last.pt", "--episodes", 3,
                   "--out", run_copy / "again.json")
    assert again.exit_code == 0, again.output
    assert json.loads((run_copy / "again.json").read_text())["returns"] == d["returns"]


def test_eval_refuses_to_overwrite_without_force(run_copy):
    assert invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 2).exit_code == 0
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 2)
    assert r.exit_code == 1 and "already exists" in one_line_error(r)
    assert invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 2, "--force").exit_code == 0


def test_eval_a_periodic_checkpoint_and_a_whole_run(run_copy):
    r = invoke("eval", run_copy / "train" / "mix-naive-s0" / "checkpoints" / "0000020.pt", "--episodes", 2)
    assert r.exit_code == 0, r.output
    assert json.loads((run_copy / "eval" / "mix-naive-s0-20.json").read_text())["step"] == 20
    r = invoke("eval", run_copy, "--episodes", 2)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines() == [str(run_copy / "eval" / "mix-naive-s0.json")]


def test_eval_video_gif(run_copy, tmp_path):
    gif = tmp_path / "ep.gif"
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 1, "--video", gif)
    assert r.exit_code == 0, r.output
    from PIL import Image

    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames >= 2 and im.size[0] > im.size[1]  # camera | top-down
    d = json.loads((run_copy / "eval" / "mix-naive-s0.json").read_text())
    assert d["video"]["frames"] == Image.open(gif).n_frames


def test_eval_bad_input(run_copy, tmp_path):
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--env", "HalfCheetah-v5", "--episodes", 1)
    assert r.exit_code == 1
    assert "is a checkpoint for uges/Monolith-v0, not HalfCheetah-v5" in one_line_error(r)
    (tmp_path / "empty").mkdir()
    r = invoke("eval", tmp_path / "empty")
    assert r.exit_code == 1 and "nothing to evaluate" in one_line_error(r)
    (tmp_path / "bare" / "train" / "x").mkdir(parents=True)
    r = invoke("eval", tmp_path / "bare")
    assert r.exit_code == 1 and "1 training run(s) without a last.pt" in one_line_error(r)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = invoke("eval", bad)
    assert r.exit_code == 1 and "it was not loaded" in one_line_error(r)
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--video", tmp_path / "x.avi")
    assert r.exit_code == 2 and ".gif or .mp4" in one_line_error(r)
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 0)
    assert r.exit_code == 2 and "--episodes" in one_line_error(r)
    r = invoke("eval", tmp_path / "nowhere")
    assert r.exit_code == 1 and "no run, training run or checkpoint" in one_line_error(r)


def test_eval_mp4_needs_an_ffmpeg_backend(run_copy, tmp_path):
    from uges_cli.rollout.video import mp4_available

    mp4 = tmp_path / "x.mp4"
    r = invoke("eval", run_copy / "train" / "mix-naive-s0", "--episodes", 1, "--video", mp4)
    if mp4_available():
        assert r.exit_code == 0, r.output
        assert mp4.stat().st_size > 0
    else:
        assert r.exit_code == 1 and "imageio" in one_line_error(r)
        assert not (run_copy / "eval" / "mix-naive-s0.json").exists()  # refused before writing anything


# --------------------------------------------------------------------------- report


def test_report_on_a_trained_run(run_copy):
    r = invoke("report", run_copy, "--n-boot", 50)
    assert r.exit_code == 0, r.output
    out = Path(r.stdout.strip().splitlines()[-1])
    assert out == run_copy / "report"
    assert {p.name for p in out.iterdir()} >= {"curves.png", "scores.csv", "report.json", "summary.md"}
    assert "naive" in r.output and "plot:" in r.output
    data = json.loads((out / "report.json").read_text())
    (g,) = data["groups"]
    assert g["sampler"] == "naive" and g["curve"]["step"] == [0, 20, 40]
    assert g["expert_trajectories"] == 1 and g["soa_trajectories"] == 2
    r = invoke("report", run_copy)
    assert r.exit_code == 1 and "already exists" in one_line_error(r)
    r = invoke("report", run_copy, "--out", run_copy / "elsewhere", "--metric", "success", "--n-boot", 10)
    assert r.exit_code == 0 and (run_copy / "elsewhere" / "curves.png").exists()


def test_report_figure_formats(run_copy):
    r = invoke("report", run_copy, "--n-boot", 10, "--format", "svg", "--format", "pdf,png")
    assert r.exit_code == 0, r.output
    out = run_copy / "report"
    assert {p.name for p in out.iterdir() if p.stem == "curves"} == {"curves.svg", "curves.pdf", "curves.png"}
    assert "plot:" in r.output and "curves.svg" in r.output  # the first format asked for
    r = invoke("report", run_copy, "--n-boot", 10, "--format", "svg", "--out", run_copy / "svg-only")
    assert r.exit_code == 0, r.output
    assert {p.suffix for p in (run_copy / "svg-only").iterdir()} == {".csv", ".json", ".md", ".svg"}  # no png/pdf


def test_report_bad_input(run_copy, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(run_copy, other)
    cfg_path = other / "train" / "mix-naive-s0" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["env_id"] = "HalfCheetah-v5"
    cfg_path.write_text(json.dumps(cfg))
    r = invoke("report", run_copy, other)
    assert r.exit_code == 2 and "different envs" in one_line_error(r)
    r = invoke("report", tmp_path / "nope")
    assert r.exit_code == 1 and "no run directory" in one_line_error(r)
    r = invoke("report", run_copy, "--metric", "speed")
    assert r.exit_code == 2 and "unknown metric" in one_line_error(r)
    r = invoke("report", run_copy, "--format", "png,gif")
    assert r.exit_code == 2 and "unknown --format 'gif' (known: png, svg, pdf)" in one_line_error(r)
    assert not (run_copy / "report").exists()  # refused before writing anything


# --------------------------------------------------------------------------- run, demo


def test_run_refuses_bad_recipes(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[train]\nsamplers = ["naive"]\nseeds = [0]\nstpes = 3\n')
    r = invoke("run", bad, "--run-dir", tmp_path / "r")
    assert r.exit_code == 2 and "unknown key train.stpes" in one_line_error(r)
    assert not (tmp_path / "r").exists()
    r = invoke("run", tmp_path / "missing.toml")
    assert r.exit_code == 2 and "no recipe at" in one_line_error(r)
    smoke = Path(__file__).resolve().parents[2] / "recipes" / "smoke.toml"
    r = invoke("run", smoke, "--set", "train.steps=abc", "--run-dir", tmp_path / "r")
    assert r.exit_code == 2 and "train.steps must be an integer" in one_line_error(r)
    r = invoke("demo", "--set", "train.samplers=[]", "--run-dir", tmp_path / "r")
    assert r.exit_code == 2 and "train.samplers is missing or empty" in one_line_error(r)


def test_help_lists_the_new_commands():
    r = invoke("--help")
    for cmd in ("eval", "report", "run", "demo"):
        assert cmd in r.output
