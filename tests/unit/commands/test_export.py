"""`uges export`: the exported file acts exactly as the checkpoint does (state and image
observations, discrete and continuous actions), in TorchScript and ONNX."""

import json
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import pytest
import torch

from uges_cli.algos.factory import make_learner
from uges_cli.commands import export
from uges_cli.config.train import TrainConfig
from uges_cli.errors import UgesError, UsageError

CASES = {
    # name: env id, env options, train options
    "state-discrete": ("uges/Monolith-v0", {"obs": "state"}, {"n_critics": 3, "n_quantiles": 8, "hidden": [32, 32]}),
    "image-discrete": ("uges/Monolith-v0", {"obs": "rgbd", "image_size": 48},
                       {"n_critics": 2, "n_quantiles": 4, "hidden": [16]}),
    "state-continuous": ("HalfCheetah-v5", {}, {"n_critics": 2, "hidden": [32, 32], "n_action_samples": 2}),
}


def random_obs(space, n, rng):
    if np.issubdtype(space.dtype, np.integer):
        return rng.integers(0, 256, size=(n, *space.shape), dtype=space.dtype)
    return (rng.normal(size=(n, *space.shape)) * 3).astype(space.dtype)


def random_batch(obs_space, act_space, rng, b=16):
    obs = torch.as_tensor(random_obs(obs_space, b, rng))
    if hasattr(act_space, "n"):
        actions = torch.as_tensor(rng.integers(0, act_space.n, size=b))
    else:
        actions = torch.as_tensor(rng.uniform(act_space.low, act_space.high, size=(b, *act_space.shape)),
                                  dtype=torch.float32)
    return {"obs": obs, "actions": actions, "rewards": torch.as_tensor(rng.normal(size=b), dtype=torch.float32),
            "next_obs": torch.as_tensor(random_obs(obs_space, b, rng)),
            "terminated": torch.zeros(b)}


def make_checkpoint(tmp_path, case):
    """A training run folder with last.pt and one periodic checkpoint, as `uges train` writes them,
    from a learner trained a few steps on random data (so its networks are not at their init)."""
    env_id, env_options, opts = CASES[case]
    env = gym.make(env_id, **env_options)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    cfg = TrainConfig(**opts).resolved_for(act_space)
    torch.manual_seed(0)
    learner = make_learner(cfg, tuple(obs_space.shape), act_space)
    rng = np.random.default_rng(1)
    for _ in range(3):
        learner.update(random_batch(obs_space, act_space, rng))
    resolved = asdict(cfg) | {"env_id": env_id, "env_options": env_options}
    out = tmp_path / "run" / "train" / case
    (out / "checkpoints").mkdir(parents=True)
    state = {"format": 1, "step": 3, "config": json.dumps(resolved), "learner": learner.state_dict(),
             "sampler": "{}", "torch_rng": torch.get_rng_state()}
    torch.save(state, out / "last.pt")
    torch.save(state, out / "checkpoints" / "0000003.pt")
    return out, learner, obs_space


@pytest.mark.parametrize("case", list(CASES))
def test_torchscript_acts_as_the_checkpoint(tmp_path, case, one_thread):
    out, learner, obs_space = make_checkpoint(tmp_path, case)
    path = export.export_policy(out, "torchscript")
    assert path == out / "policy.pt"
    extra = {"uges.json": ""}
    policy = torch.jit.load(str(path), _extra_files=extra)
    facts = json.loads(extra["uges.json"])
    assert facts["step"] == 3 and facts["observation"]["shape"] == list(obs_space.shape)
    obs = random_obs(obs_space, 100, np.random.default_rng(2))
    want = learner.act(torch.as_tensor(obs))
    got = policy(torch.as_tensor(obs))
    assert got.dtype == want.dtype and got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    # the batch size is free: one observation at a time acts the same
    torch.testing.assert_close(policy(torch.as_tensor(obs[:1])), want[:1], rtol=0, atol=1e-6)


@pytest.mark.parametrize("case", list(CASES))
def test_onnx_acts_as_the_checkpoint(tmp_path, case, one_thread):
    pytest.importorskip("onnx", reason="the onnx extra is not installed")
    pytest.importorskip("onnxscript", reason="the onnx extra is not installed")
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime (test extra) is not installed")
    import onnx

    out, learner, obs_space = make_checkpoint(tmp_path, case)
    path = export.export_policy(out, "onnx", out=tmp_path / "p.onnx")
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert json.loads(meta["uges"])["env_id"] == CASES[case][0]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    obs = random_obs(obs_space, 100, np.random.default_rng(3))
    (got,) = session.run(["action"], {"obs": obs})
    want = learner.act(torch.as_tensor(obs)).numpy()
    if np.issubdtype(want.dtype, np.integer):
        # argmax may only differ where two actions' Q are equal to float precision
        q = learner.q_values(torch.as_tensor(obs)).mean(dim=0).numpy()
        top2 = np.sort(q, axis=-1)[:, -2:]
        differ = got != want
        assert np.all(top2[differ, 1] - top2[differ, 0] < 1e-5), (got, want)
        assert differ.sum() <= 1
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    (one,) = session.run(["action"], {"obs": obs[:1]})
    assert one.shape[0] == 1


def test_checkpoint_step_default_name_and_refusals(tmp_path):
    out, _, _ = make_checkpoint(tmp_path, "state-discrete")
    path = export.export_policy(out, "torchscript", step=3)
    assert path == out / "policy-3.pt"
    with pytest.raises(UgesError, match="already exists"):
        export.export_policy(out, "torchscript", step=3)
    before = path.read_bytes()
    assert export.export_policy(out, "torchscript", step=3, force=True) == path
    assert torch.jit.load(str(path)) is not None and path.read_bytes() != b""
    assert len(before) > 0
    with pytest.raises(UgesError, match=r"no checkpoint at step 7 \(steps: 3\)"):
        export.export_policy(out, "torchscript", step=7)
    with pytest.raises(UsageError, match="--format must be one of torchscript, onnx"):
        export.export_policy(out, "tflite")
    with pytest.raises(UgesError, match="no training run or checkpoint"):
        export.export_policy(tmp_path / "nothing", "torchscript")
    with pytest.raises(UsageError, match="already a checkpoint file"):
        export.export_policy(out / "last.pt", "torchscript", step=3)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UgesError, match="not loaded"):
        export.export_policy(tmp_path / "junk.pt", "torchscript", out=tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()
    assert sorted(p.name for p in out.iterdir()) == ["checkpoints", "last.pt", "policy-3.pt"]  # no temp left


def test_missing_onnx_extra_is_one_line(tmp_path, monkeypatch):
    import builtins

    out, _, _ = make_checkpoint(tmp_path, "state-discrete")
    real = builtins.__import__

    def no_onnx(name, *a, **kw):
        if name.split(".")[0] in ("onnx", "onnxscript"):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_onnx)
    with pytest.raises(UgesError, match=r"pip install 'uges\[onnx\]'") as e:
        export.export_policy(out, "onnx")
    assert "\n" not in str(e.value)
    assert not (out / "policy.onnx").exists()


def test_uges_export_command(tmp_path):
    from typer.testing import CliRunner

    from uges_cli.cli import app

    runner = CliRunner()
    run = str(tmp_path / "run")
    assert runner.invoke(app, ["collect", "--policy", "scripted", "--episodes", "3", "--run-dir", run]).exit_code == 0
    r = runner.invoke(app, ["train", "--dataset", "scripted", "--sampler", "naive", "--steps", "6", "--eval-every", "0",
                            "--eval-episodes", "1", "--checkpoint-every", "3", "--critics", "2", "--quantiles", "2",
                            "--hidden", "8", "--run-dir", run])
    assert r.exit_code == 0, r.output
    out = tmp_path / "run" / "train" / "scripted-naive-s0"
    r = runner.invoke(app, ["export", str(out), "--checkpoint", "3"])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == str(out / "policy-3.pt")
    policy = torch.jit.load(str(out / "policy-3.pt"))
    obs = torch.zeros(4, 7)
    assert policy(obs).shape == (4,) and policy(obs).dtype == torch.int64
    r = runner.invoke(app, ["export", str(out), "--checkpoint", "3"])
    assert r.exit_code == 1 and "already exists" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["export", str(out), "--format", "keras"])
    assert r.exit_code == 2 and "--format must be one of" in r.output


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_exported_files_take_the_users_umask(tmp_path, fmt, one_thread):
    # They were 0600 (the temporary file's mode): a policy file is made to be copied to a robot.
    import os

    out, _, _ = make_checkpoint(tmp_path, "state-discrete")
    before = os.umask(0o022)
    try:
        path = export.export_policy(out, fmt)
        os.umask(0o027)
        other = export.export_policy(out, fmt, out=tmp_path / f"other.{fmt}")
    finally:
        os.umask(before)
    assert (path.stat().st_mode & 0o777, other.stat().st_mode & 0o777) == (0o644, 0o640)


def test_the_onnx_extra_runs_what_it_exports():
    # pip install "uges[onnx]" must bring what a user needs to run the file, not only to write it.
    from pathlib import Path

    import tomllib

    pyproject = tomllib.loads((Path(__file__).resolve().parents[3] / "pyproject.toml").read_text())
    extras = pyproject["project"]["optional-dependencies"]
    for extra in ("onnx", "export"):
        names = {req.split(">")[0].split("=")[0].split("<")[0].strip() for req in extras[extra]}
        assert {"onnx", "onnxscript", "onnxruntime"} <= names, (extra, names)
    assert any(req.startswith("onnxruntime") for req in extras["test"])  # so the ONNX tests run the files
