"""``collect --import`` of a dataset whose dtype differs from the env's (issue 29, class 5).

A float32 HalfCheetah dataset (HalfCheetah-v5 observes float64, same shape and
bounds) is imported, cast losslessly to float64, and trains; a float64 dataset for
a float32 env (Monolith) is refused, saying that information would be lost.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from typer.testing import CliRunner

from uges_cli.cli import app
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_read import open_dataset
from uges_cli.data.minari_write import write_dataset

runner = CliRunner()


def _episodes(rng, obs_shape, obs_dtype, act_space, n=2, length=5):
    out = []
    for _ in range(n):
        obs = rng.normal(size=(length + 1, *obs_shape)).astype(obs_dtype)
        acts = np.stack([act_space.sample() for _ in range(length)])
        terms = np.zeros(length, bool)
        terms[-1] = True
        out.append(Episode(obs, acts, rng.normal(size=length), terms, np.zeros(length, bool), "soa", None))
    return out


def _dataset(path, env_id, obs_dtype, rng):
    env = gym.make(env_id)
    try:
        env.action_space.seed(0)
        sp = env.observation_space
        obs_space = gym.spaces.Box(sp.low.astype(obs_dtype), sp.high.astype(obs_dtype), sp.shape, obs_dtype)
        write_dataset(path, _episodes(rng, sp.shape, obs_dtype, env.action_space), observation_space=obs_space,
                      action_space=env.action_space, env_spec=env.spec, algorithm_name="soa",
                      description="dtype test")
    finally:
        env.close()
    return path


def test_float32_data_for_a_float64_env_is_cast_and_trains(tmp_path):
    rng = np.random.default_rng(0)
    src = _dataset(tmp_path / "hc32-v0", "HalfCheetah-v5", np.float32, rng)
    assert open_dataset(src).observation_space.dtype == np.float32
    run = tmp_path / "run"
    r = runner.invoke(app, ["collect", "--import", str(src), "--label", "soa", "--env", "HalfCheetah-v5",
                            "--success-return", "0", "--run-dir", str(run)])
    assert r.exit_code == 0, r.output
    copy = open_dataset(run / "datasets" / "soa-v0")
    assert copy.observation_space == gym.make("HalfCheetah-v5").observation_space  # float64 now
    ep = next(copy.iter_episodes())
    assert ep.observations.dtype == np.float64
    src_ep = next(open_dataset(src).iter_episodes())
    assert np.array_equal(ep.observations, src_ep.observations.astype(np.float64))  # nothing lost
    assert copy.uges["imported_from"]["cast"] == {"observation": "float32 -> float64"}
    r = runner.invoke(app, ["train", "--dataset", "soa", "--sampler", "naive", "--steps", "2", "--critics", "2",
                            "--hidden", "8", "--batch-size", "4", "--eval-every", "0", "--eval-episodes", "1",
                            "--checkpoint-every", "2", "--log-every", "1", "--run-dir", str(run)])
    assert r.exit_code == 0, r.output


def test_float64_data_for_a_float32_env_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    src = _dataset(tmp_path / "m64-v0", "uges/Monolith-v0", np.float64, rng)
    run = tmp_path / "run"
    r = runner.invoke(app, ["collect", "--import", str(src), "--label", "soa", "--env", "uges/Monolith-v0",
                            "--run-dir", str(run)])
    assert r.exit_code != 0
    lines = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "does not fit" in lines[0] and "float64 -> float32 would lose information" in lines[0]
    assert not (run / "datasets" / "soa-v0").exists()
