"""`uges train` with the UGES rules: their decisions log, matched controls, return weighting."""

import numpy as np
import pytest
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.commands.train import TrainConfig, train
from uges_cli.errors import UgesError
from uges_cli.run.run_dir import RunDir
from uges_cli.sampling.decisions import read_decisions

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory):
    rd = tmp_path_factory.mktemp("run")
    assert run("collect", "--policy", "random", "--episodes", "10", "--run-dir", rd).exit_code == 0
    assert run("collect", "--policy", "human-model", "--episodes", "5", "--run-dir", rd).exit_code == 0
    r = run("mix", "--soa", "random", "--expert", "human-model", "--ratio", "1:1", "--run-dir", rd)
    assert r.exit_code == 0, r.output
    return rd


def tiny(**kw):
    base = dict(dataset="mix", sampler="uges", steps=60, n_critics=2, n_quantiles=8, hidden=[32, 32],
                batch_size=16, eval_every=0, eval_episodes=2, checkpoint_every=20, log_every=10,
                target_update_interval=20, uges_window=20)
    base.update(kw)
    return TrainConfig(**base)


def test_detrended_is_the_default_rule_and_every_decision_is_logged(mixed_run):
    assert TrainConfig().threshold == "detrended"
    d = read_decisions(train(tiny(name="d"), RunDir(mixed_run)).path)
    assert d.step.tolist() == list(range(1, 61))
    assert set(np.unique(d.expert_share)) <= {0.0, 1.0}
    assert np.isfinite(d.signal).all()  # log relative sigma less its level: any sign
    assert d.share <= 0.25 + 1e-9  # the default expert budget
    assert d.rule.startswith("detrended")


def test_quantile_rule_logs_the_relative_spread(mixed_run):
    res = train(tiny(name="q", threshold="quantile"), RunDir(mixed_run))
    d = read_decisions(res.path)
    assert d.step.tolist() == list(range(1, 61))
    assert set(np.unique(d.expert_share)) <= {0.0, 1.0}
    assert np.isfinite(d.signal).all() and (d.signal >= 0).all() and (d.signal < 1).all()
    assert d.share <= 0.25 + 1e-9  # the default expert budget of the quantile rule
    assert d.rule.startswith("quantile")


def test_resumed_run_has_the_uninterrupted_decisions(mixed_run):
    rd = RunDir(mixed_run)
    full = read_decisions(train(tiny(name="full"), rd).path)

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["kind"] == "train" and rec["step"] >= 50:
            raise Stop

    with pytest.raises(Stop):
        train(tiny(name="cut"), rd, on_progress=interrupt)
    resumed = read_decisions(train(tiny(name="cut", resume=True), rd).path)
    for field in ("step", "expert_share", "signal", "eps"):
        assert np.array_equal(getattr(full, field), getattr(resumed, field), equal_nan=True), field


def test_matched_controls_copy_the_uges_run(mixed_run):
    rd = RunDir(mixed_run)
    with pytest.raises(UgesError, match="train that run first"):
        train(tiny(sampler="shuffled", seed=3), rd)
    uges = read_decisions(train(tiny(seed=3), rd).path)
    ratio = read_decisions(train(tiny(sampler="ratio", expert_ratio="match:uges", seed=3), rd).path)
    shuffled = read_decisions(train(tiny(sampler="shuffled", seed=3), rd).path)
    assert shuffled.expert_batches == uges.expert_batches
    assert not np.array_equal(shuffled.expert_share, uges.expert_share)  # same count, other steps
    assert 0 < ratio.share < 1 and abs(ratio.share - uges.share) < 0.1  # fractional share of every batch


def test_uges_options_leave_other_runs_valid_and_stale_controls_are_refused(mixed_run):
    from dataclasses import replace

    from uges_cli.run.tasks import train_status

    rd = RunDir(mixed_run)
    cells = {name: tiny(sampler=name, seed=7, threshold="quantile", expert_ratio="match:uges")
             for name in ("uges", "ratio", "naive")}
    for cfg in cells.values():
        train(cfg, rd)
    # another UGES rule: naive never read it, so its run stands; UGES's own run does not
    assert train_status(rd, replace(cells["naive"], threshold="detrended"))[0] == "done"
    with pytest.raises(UgesError, match="another config .*threshold"):
        train_status(rd, replace(cells["uges"], threshold="detrended"))
    assert train_status(rd, cells["ratio"])[0] == "done"
    # UGES trained again with another share: the ratio control matched the earlier run
    train(replace(cells["uges"], threshold="1e-9", force=True), rd)
    with pytest.raises(UgesError, match="trained again since"):
        train_status(rd, cells["ratio"])
    with pytest.raises(UgesError, match="differs in matched_share"):
        train(replace(cells["ratio"], steps=80, resume=True), rd)


def test_return_weighted_trains_without_labels(mixed_run):
    d = read_decisions(train(tiny(sampler="return-weighted", name="rw"), RunDir(mixed_run)).path)
    assert d.sampler == "return-weighted" and 0 < d.share < 1


@pytest.mark.parametrize("args, message", [
    (["--sampler", "uges", "--critics", "1"], "needs an ensemble"),
    (["--sampler", "ratio", "--expert-ratio", "1.5"], "--expert-ratio must be a share"),
    (["--sampler", "ratio", "--expert-ratio", "match:nobody"], "is not a sampler"),
    (["--uges-quantile", "1"], "--uges-quantile"),
    (["--expert-budget", "0"], "--expert-budget"),
])
def test_bad_sampler_options(mixed_run, args, message):
    r = run("train", "--steps", "5", *args, "--run-dir", mixed_run)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output


def test_calibrated_rule_holds_eps_after_calibration_and_resumes_exactly(mixed_run):
    rd = RunDir(mixed_run)
    cal = dict(threshold="calibrated", calibration_steps=20)
    full = read_decisions(train(tiny(name="cal-full", **cal), rd).path)
    assert full.rule.startswith("calibrated")
    assert np.isnan(full.eps[:20]).all() and np.unique(full.eps[20:]).size == 1  # calibrated once, then held
    assert full.eps[-1] == pytest.approx(np.quantile(full.signal[:20].astype(np.float64), 0.8), rel=1e-5)
    assert np.array_equal(full.expert_share[20:] == 1.0, full.signal[20:] > full.eps[20:])

    class Stop(Exception):
        pass

    def interrupt(rec):
        if rec["kind"] == "train" and rec["step"] >= 30:
            raise Stop

    with pytest.raises(Stop):
        train(tiny(name="cal-cut", **cal), rd, on_progress=interrupt)  # checkpoint at 20: the end of calibration
    resumed = read_decisions(train(tiny(name="cal-cut", resume=True, **cal), rd).path)
    for field in ("expert_share", "signal", "eps"):
        assert np.array_equal(getattr(full, field), getattr(resumed, field), equal_nan=True), field


def test_schedule_control_on_the_command_line(mixed_run):
    uges = read_decisions(train(tiny(seed=5), RunDir(mixed_run)).path)
    n = uges.expert_batches
    assert 0 < n < 60
    common = ["--steps", 60, "--critics", 2, "--quantiles", 8, "--hidden", "32,32", "--batch-size", 16,
              "--eval-every", 0, "--eval-episodes", 2, "--checkpoint-every", 20, "--log-every", 10,
              "--target-update", 20, "--uges-window", 20, "--seed", 5, "--run-dir", mixed_run]
    r = run("train", "--sampler", "schedule", "--schedule", "front-loaded", *common)
    assert r.exit_code == 0, r.output
    d = read_decisions(mixed_run / "train" / "mix-schedule-s5")
    assert d.sampler == "schedule" and d.expert_batches == n
    assert (d.expert_share[:n] == 1.0).all() and (d.expert_share[n:] == 0.0).all()
    r = run("train", "--sampler", "schedule", "--name", "sched-decaying", *common)  # the default: decaying
    assert r.exit_code == 0, r.output
    d = read_decisions(mixed_run / "train" / "sched-decaying")
    assert d.expert_batches == n and d.expert_share[:30].sum() > d.expert_share[30:].sum()


def test_failures_removed_trains_on_successful_soa_episodes_only(mixed_run):
    from uges_cli.data.replay import ReplayData
    from uges_cli.run.run_dir import resolve_dataset
    from uges_cli.sampling.setup import build_sampler

    rd = RunDir(mixed_run)
    # the failures the SOA took to reach its successes are kept in this mix, so there is something to remove
    r = run("mix", "--soa", "random", "--expert", "human-model", "--ratio", "1:1", "--include-unsuccessful",
            "--name", "mixf", "--run-dir", mixed_run)
    assert r.exit_code == 0, r.output
    cfg = tiny(dataset="mixf", sampler="failures-removed")
    d = read_decisions(train(cfg, rd).path)
    assert d.sampler == "failures-removed" and 0 < d.share < 1
    data = ReplayData.from_dataset(resolve_dataset("mixf", rd))
    success = [m.get("success") for m in data.reader.episode_metadata()]
    soa_episodes = np.unique(data.transitions.episode[data.roles.soa])
    assert not all(success[e] for e in soa_episodes)  # failed D_SOA episodes are there
    s = build_sampler(cfg, data.roles.soa, data.roles.expert, episode_of=data.transitions.episode,
                      episode_success=success)
    drawn = np.concatenate([s.next_batch() for _ in range(200)])
    soa_drawn = np.intersect1d(drawn, data.roles.soa)
    assert len(soa_drawn) and all(success[e] for e in np.unique(data.transitions.episode[soa_drawn]))


def test_controls_and_the_calibrated_rule_train_fused_as_alone(mixed_run):
    """A fused group (one stacked ensemble; the calibrated rule probed by the group's own pass) decides as alone."""
    from uges_cli.commands.train import train_group

    rd = RunDir(mixed_run)
    train(tiny(seed=6), rd)  # the UGES run the schedule control matches
    kinds = {"cal": dict(threshold="calibrated", calibration_steps=20), "sch": dict(sampler="schedule"),
             "fr": dict(sampler="failures-removed")}
    alone = {k: read_decisions(train(tiny(seed=6, name=f"{k}-alone", **kw), rd).path) for k, kw in kinds.items()}
    results = train_group([tiny(seed=6, name=f"{k}-fused", **kw) for k, kw in kinds.items()], rd)
    for k, res in zip(kinds, results):
        assert not isinstance(res, Exception), res
        fused = read_decisions(res.path)
        for field in ("expert_share", "signal", "eps"):
            assert np.array_equal(getattr(alone[k], field), getattr(fused, field), equal_nan=True), (k, field)


@pytest.mark.parametrize("args, message", [
    (["--threshold", "calibrated", "--calibration-steps", "0"], "--calibration-steps"),
    (["--threshold", "calibrated", "--calibration-steps", "5"], "is not below --steps 5"),
    (["--sampler", "schedule", "--schedule", "weekly"], "--schedule must be one of front-loaded, decaying"),
    (["--sampler", "schedule", "--match", "schedule"], "--match must name the sampler"),
    (["--sampler", "schedule", "--algo", "bc"], "no Q-ensemble"),
])
def test_bad_new_sampler_options(mixed_run, args, message):
    r = run("train", "--steps", "5", *args, "--run-dir", mixed_run)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output


def test_the_new_options_are_in_the_help():
    import re

    out = re.sub(r"\x1b\[[0-9;]*m", "", run("train", "--help").output)
    for flag in ("--calibration-steps", "--schedule", "failures-removed", "calibrated"):
        assert flag in out, flag
