"""`uges train`: outputs, metrics log, checkpoints, exact resume, bad input."""

import json

import pytest
import torch
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.train import TrainConfig, read_metrics, train
from uges_cli.run.run_dir import RunDir

runner = CliRunner()
TINY = ["--critics", "2", "--quantiles", "8", "--hidden", "32,32", "--batch-size", "16",
        "--eval-episodes", "3", "--target-update", "20"]


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("run")
    assert run("collect", "--policy", "random", "--episodes", "12", "--run-dir", rd).exit_code == 0
    assert run("collect", "--policy", "scripted", "--episodes", "6", "--run-dir", rd).exit_code == 0
    r = run("mix", "--soa", "random", "--expert", "scripted", "--ratio", "1:1", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    return rd


def tiny_config(**kw):
    base = dict(dataset="mix", sampler="uges", steps=60, n_critics=2, n_quantiles=8, hidden=[32, 32],
                batch_size=16, eval_every=30, eval_episodes=2, checkpoint_every=20, log_every=10,
                target_update_interval=20)
    base.update(kw)
    return TrainConfig(**base)


def _weights(path):
    return torch.load(path, weights_only=True)["learner"]


def _same_state(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same_state(a[k], b[k])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same_state(x, y)
    else:
        assert a == b


def _comparable_metrics(path):
    return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in read_metrics(path)]


def test_train_writes_run_layout(mixed_run):
    r = run("train", "--dataset", "mix", "--sampler", "uges", "--steps", "40", "--eval-every", "20",
            "--checkpoint-every", "20", "--log-every", "10", *TINY, "--run-dir", mixed_run)
    assert r.exit_code == 0, r.output
    out = mixed_run / "train" / "mix-uges-s0"
    assert r.stdout.strip().splitlines()[-1] == str(out)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["sampler"] == "uges" and cfg["n_critics"] == 2 and cfg["dataset_hash"].startswith("sha256:")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["0000020.pt", "0000040.pt"]
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert ckpt["step"] == 40
    recs = read_metrics(out / "metrics.jsonl")
    evals = [x for x in recs if x["kind"] == "eval"]
    trains = [x for x in recs if x["kind"] == "train"]
    assert [e["step"] for e in evals] == [0, 20, 40]
    assert [t["step"] for t in trains] == [10, 20, 30, 40]
    for t in trains:
        for key in ("loss", "td_loss", "cql_loss", "q_mean", "sigma", "expert_share", "eps", "steps_per_s"):
            assert key in t
        assert 0.0 <= t["expert_share"] <= 1.0 and t["sigma"] >= 0
    assert {"return_mean", "success_rate", "length_mean", "normalized_score"} <= evals[0].keys()
    entry = json.loads((mixed_run / "manifest.json").read_text())["entries"][-1]
    assert entry["command"] == "train" and entry["inputs"]["content_hash"] == cfg["dataset_hash"]


@pytest.mark.parametrize("sampler", ["naive", "uges"])
def test_resume_after_interruption_gives_the_same_result(mixed_run, sampler):
    rd = RunDir(mixed_run)
    full = train(tiny_config(sampler=sampler, name=f"full-{sampler}"), rd)

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["step"] >= 50 and rec["kind"] == "train":
            raise Stop  # after the checkpoint at 40, mid-interval

    with pytest.raises(Stop):
        train(tiny_config(sampler=sampler, name=f"cut-{sampler}"), rd, on_progress=interrupt)
    assert torch.load(rd.train_dir(f"cut-{sampler}") / "last.pt", weights_only=True)["step"] == 40
    resumed = train(tiny_config(sampler=sampler, name=f"cut-{sampler}", resume=True), rd)
    _same_state(_weights(full.path / "last.pt"), _weights(resumed.path / "last.pt"))
    assert _comparable_metrics(full.path / "metrics.jsonl") == _comparable_metrics(resumed.path / "metrics.jsonl")


def test_same_seed_same_run(mixed_run):
    rd = RunDir(mixed_run)
    a = train(tiny_config(steps=20, name="seed-a"), rd)
    b = train(tiny_config(steps=20, name="seed-b"), rd)
    c = train(tiny_config(steps=20, name="seed-c", seed=1), rd)
    _same_state(_weights(a.path / "last.pt"), _weights(b.path / "last.pt"))
    with pytest.raises(AssertionError):
        _same_state(_weights(a.path / "last.pt"), _weights(c.path / "last.pt"))


@pytest.mark.parametrize(
    "args, code, message",
    [
        (["--sampler", "greedy"], 2, "unknown sampler"),
        (["--threshold", "0"], 2, "--threshold must be"),
        (["--threshold", "-3"], 2, "--threshold must be"),
        (["--threshold", "big"], 2, "--threshold must be"),
        (["--steps", "0"], 2, "--steps must be a positive"),
        (["--dataset", "nothing"], 1, "no dataset 'nothing'"),
        (["--dataset", "random", "--sampler", "uges"], 2, "needs D_SOA (role 'soa') and D_H (role 'expert')"),
        (["--dataset", "scripted", "--sampler", "soa-only"], 2, "has no D_SOA"),
        (["--hidden", "a,b"], 2, "--hidden"),
        (["--resume", "--name", "never-ran"], 1, "nothing to resume"),
    ],
)
def test_bad_train_input(mixed_run, args, code, message):
    r = run("train", "--steps", "10", *TINY, *args, "--run-dir", mixed_run)
    assert r.exit_code == code, r.output
    assert message in r.output and "Traceback" not in r.output


def test_existing_run_and_config_mismatch(mixed_run):
    args = ["train", "--steps", "20", "--eval-every", "0", "--checkpoint-every", "10", *TINY, "--name", "dup"]
    assert run(*args, "--run-dir", mixed_run).exit_code == 0
    before = (mixed_run / "train" / "dup" / "last.pt").read_bytes()
    r = run(*args, "--run-dir", mixed_run)
    assert r.exit_code == 1 and "already exists" in r.output
    r = run(*args, "--resume", "--lr", "0.5", "--run-dir", mixed_run)  # config.json fixes --lr: refused
    assert r.exit_code == 2 and "with a different --lr" in r.output
    assert (mixed_run / "train" / "dup" / "last.pt").read_bytes() == before
    r = run(*args[:2], "30", *args[3:], "--resume", "--run-dir", mixed_run)  # more steps: allowed
    assert r.exit_code == 0, r.output
    assert torch.load(mixed_run / "train" / "dup" / "last.pt", weights_only=True)["step"] == 30
    r = run("train", "--resume", mixed_run / "train" / "dup", "--steps", "40")  # the folder is enough
    assert r.exit_code == 0, r.output
    assert torch.load(mixed_run / "train" / "dup" / "last.pt", weights_only=True)["step"] == 40


def test_resume_by_folder_with_more_steps_matches_an_uninterrupted_run(mixed_run):
    """A run started without --name resumes from its folder alone; a bigger --steps continues it."""
    args = ["train", "--eval-every", "0", "--checkpoint-every", "10", "--seed", "7", *TINY, "--run-dir", mixed_run]
    r = run(*args, "--steps", "20")
    assert r.exit_code == 0, r.output
    folder = mixed_run / "train" / "mix-uges-s7"
    assert folder.is_dir(), r.output
    r = run("train", "--resume", folder, "--steps", "30")
    assert r.exit_code == 0, r.output
    assert torch.load(folder / "last.pt", weights_only=True)["step"] == 30
    r = run(*args, "--steps", "30", "--name", "straight-30")
    assert r.exit_code == 0, r.output
    _same_state(_weights(mixed_run / "train" / "straight-30" / "last.pt"), _weights(folder / "last.pt"))
    # The shorter run logged its own last step (20) too; from there on the logs agree.
    resumed, straight = (_comparable_metrics(f / "metrics.jsonl") for f in (folder, mixed_run / "train" / "straight-30"))
    assert resumed[-1] == straight[-1] and resumed[-1]["step"] == 30


def test_cli_defaults_match_the_config_defaults():
    """The typer options repeat TrainConfig's defaults (to keep `uges --help` free of torch); keep them equal."""
    import typer.main

    cmd = typer.main.get_command(app).commands["train"]
    cli_defaults = {p.name: p.default for p in cmd.params}
    cfg = TrainConfig()
    for field in ("sampler", "threshold", "threshold_scale", "expert_ratio", "steps", "seed", "batch_size",
                  "n_critics", "n_quantiles", "lr", "gamma", "alpha", "target_update_interval", "eval_every",
                  "eval_episodes", "checkpoint_every", "log_every", "device"):
        assert cli_defaults[field] == getattr(cfg, field), field
    assert cli_defaults["hidden"] == ",".join(map(str, cfg.hidden))
