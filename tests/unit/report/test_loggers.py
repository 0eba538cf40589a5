"""Live loggers: namespaced names, TensorBoard read back by its own reader, W&B offline, CSV, resume."""

import csv
import json

import pytest

from uges_cli.errors import UgesError, UsageError
from uges_cli.report import loggers

TRAIN = {"kind": "train", "step": 10, "loss": 1.5, "td_loss": 1.0, "cql_loss": 0.5, "q_mean": 0.2, "sigma": 0.03,
         "expert_share": 0.25, "eps": float("nan"), "steps_per_s": 40.0}
EVAL = {"kind": "eval", "step": 10, "episodes": 5, "return_mean": 0.6, "return_std": 0.49, "success_rate": 0.6,
        "length_mean": 42.0, "normalized_score": None}


def records(steps):
    for s in steps:
        yield {**TRAIN, "step": s, "loss": float(s)}
        yield {**EVAL, "step": s, "return_mean": s / 100}


def test_metric_names_are_namespaced_and_finite_only():
    assert loggers.metric_names(TRAIN) == {
        "train/loss": 1.5, "train/td_loss": 1.0, "train/cql_loss": 0.5, "train/q_mean": 0.2,
        "uges/sigma": 0.03, "uges/expert_share": 0.25, "perf/steps_per_s": 40.0,
    }  # eps is NaN before UGES has one: nothing to plot
    assert loggers.metric_names(EVAL) == {
        "eval/episodes": 5.0, "eval/return": 0.6, "eval/return_std": 0.49, "eval/success_rate": 0.6,
        "eval/length": 42.0,
    }
    assert loggers.metric_names({"kind": "train", "step": 1, "eps": 0.1, "actor_loss": 2.0, "signal": 0.4}) == {
        "uges/eps": 0.1, "train/actor_loss": 2.0, "uges/signal": 0.4}


def test_parse_loggers():
    assert loggers.parse_loggers(["csv", "tensorboard,csv", " wandb "]) == ["csv", "tensorboard", "wandb"]
    assert loggers.parse_loggers(None) == []
    with pytest.raises(UsageError, match="--logger must be one of tensorboard, wandb, csv, got 'mlflow'"):
        loggers.parse_loggers(["mlflow"])


def read_tensorboard(path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(path))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_events_read_back_with_tensorboards_reader(tmp_path):
    pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed")
    with loggers.open_loggers(["tensorboard"], tmp_path, run_name="r", config={}) as log:
        for rec in records([0, 10, 20]):
            log.log(rec)
    scalars = read_tensorboard(tmp_path / "tensorboard")
    assert scalars["train/loss"] == [(0, 0.0), (10, 10.0), (20, 20.0)]
    assert [s for s, _ in scalars["eval/return"]] == [0, 10, 20]
    assert scalars["eval/return"][2][1] == pytest.approx(0.2)
    assert {"uges/sigma", "uges/expert_share", "eval/success_rate", "perf/steps_per_s"} <= set(scalars)
    assert "uges/eps" not in scalars


def test_tensorboard_resume_drops_what_came_after_the_checkpoint(tmp_path):
    pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed")
    # first run got to step 30 and was killed; its checkpoint is at 20
    with loggers.open_loggers(["tensorboard"], tmp_path, run_name="r", config={}) as log:
        for rec in records([0, 10, 20, 30]):
            log.log({**rec, "loss": -1.0} if rec["kind"] == "train" else rec)
    with loggers.open_loggers(["tensorboard"], tmp_path, run_name="r", config={}, resume_step=20) as log:
        for rec in records([30, 40]):
            log.log(rec)
    loss = read_tensorboard(tmp_path / "tensorboard")["train/loss"]
    assert [s for s, _ in loss] == [0, 10, 20, 30, 40]
    assert dict(loss)[30] == 30.0  # the resumed run's value, not the killed one's


def test_csv_has_a_column_per_metric_and_resumes(tmp_path):
    with loggers.open_loggers(["csv"], tmp_path, run_name="r", config={}) as log:
        log.log({**EVAL, "step": 0})  # eval first (as training starts), then train lines add columns
        for rec in records([10, 20, 30]):
            log.log(rec)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [r["step"] for r in rows] == ["0", "10", "10", "20", "20", "30", "30"]
    assert rows[0]["eval/return"] == "0.6" and rows[0]["train/loss"] == ""
    assert float(rows[5]["train/loss"]) == 30.0 and rows[5]["eval/return"] == ""
    with loggers.open_loggers(["csv"], tmp_path, run_name="r", config={}, resume_step=20) as log:
        log.log({**TRAIN, "step": 30, "loss": 99.0})
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [r["step"] for r in rows] == ["0", "10", "10", "20", "20", "30"]
    assert float(rows[-1]["train/loss"]) == 99.0


def test_wandb_runs_offline_without_network(tmp_path, monkeypatch):
    pytest.importorskip("wandb", reason="the wandb extra is not installed")
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("WANDB_API_KEY", "")  # no credentials: online mode would fail
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "elsewhere"))
    with loggers.open_loggers(["wandb"], tmp_path, run_name="uges-test", config={"seed": 3}) as log:
        for rec in records([0, 10]):
            log.log(rec)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    run_id = (tmp_path / "wandb" / "run-id").read_text().strip()
    assert runs[0].name.endswith(run_id)
    assert list(runs[0].glob("run-*.wandb"))  # the offline log that `wandb sync` uploads


def test_missing_extra_is_one_line_naming_it(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "tensorboard" else real(n, *a))
    with pytest.raises(UgesError, match=r"needs the tensorboard package: pip install 'uges\[tensorboard\]'") as e:
        loggers.check_available(["csv", "tensorboard"])
    assert "\n" not in str(e.value)


def test_no_loggers_is_a_no_op(tmp_path):
    with loggers.open_loggers([], tmp_path, run_name="r", config={}) as log:
        log.log(TRAIN)
    assert list(tmp_path.iterdir()) == []


def test_uges_train_logs_live_and_a_resume_continues_the_logs(tmp_path):
    pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed")
    from typer.testing import CliRunner

    from uges_cli.cli import app

    runner = CliRunner()
    run = str(tmp_path / "run")
    r = runner.invoke(app, ["collect", "--policy", "scripted", "--episodes", "4", "--run-dir", run])
    assert r.exit_code == 0, r.output
    tiny = ["--dataset", "scripted", "--sampler", "naive", "--eval-every", "10", "--eval-episodes", "1",
            "--log-every", "5", "--checkpoint-every", "10", "--critics", "2", "--quantiles", "2", "--hidden", "8",
            "--run-dir", run]
    r = runner.invoke(app, ["train", "--steps", "10", "--logger", "tensorboard", "--logger", "csv", *tiny])
    assert r.exit_code == 0, r.output
    out = tmp_path / "run" / "train" / "scripted-naive-s0"
    r = runner.invoke(app, ["train", "--resume", "--steps", "20", "--logger", "tensorboard,csv", *tiny])
    assert r.exit_code == 0, r.output
    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    scalars = read_tensorboard(out / "tensorboard")
    train_steps = [m["step"] for m in metrics if m["kind"] == "train"]
    assert [s for s, _ in scalars["train/loss"]] == train_steps == [5, 10, 15, 20]
    assert [v for _, v in scalars["train/loss"]] == pytest.approx([m["loss"] for m in metrics if m["kind"] == "train"])
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [m["step"] for m in metrics]
    r = runner.invoke(app, ["train", "--steps", "5", "--logger", "mlflow", "--force", *tiny])
    assert r.exit_code == 2 and "--logger must be one of" in r.output
