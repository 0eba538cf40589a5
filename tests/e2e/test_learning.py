"""Learning is tested by learning: short offline runs must get clearly better than their start.

Discrete CQL on Monolith `state` and on Monolith's 48x48 depth camera (one CNN per
member, in the arithmetic ``precision="auto"`` picks: bf16 convolutions on CPUs with
AVX512-BF16/AMX); CQL-SAC on Pendulum-v1 (a small continuous task).
"""

import gymnasium as gym
import numpy as np

from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.commands.train import TrainConfig, train
from uges_cli.data.minari_write import write_dataset
from uges_cli.report.metrics_log import read_metrics
from uges_cli.rollout.core import SuccessRule, collect_episodes
from uges_cli.run.run_dir import RunDir


def test_short_cql_run_beats_its_start(tmp_path):
    run = RunDir(tmp_path)
    collect(CollectConfig(policy="random", episodes=60, seed=0), run)
    collect(CollectConfig(policy="scripted", episodes=20, seed=100), run)
    mix(MixConfig(soa="random", expert="scripted", ratio="2:1"), run)
    result = train(TrainConfig(dataset="mix", sampler="uges", steps=1000, seed=0, n_critics=2, n_quantiles=16,
                               hidden=[64, 64], batch_size=32, alpha=4.0, target_update_interval=100,
                               eval_every=0, eval_episodes=20, checkpoint_every=1000, log_every=100), run)
    start, end = result.first_eval["success_rate"], result.final_eval["success_rate"]
    # an untrained greedy policy almost never reaches the monolith; the scripted expert always does
    assert end >= start + 0.4, (start, end)
    assert end >= 0.7, (start, end)


def test_short_cql_run_on_depth_images_beats_its_start(tmp_path):
    run = RunDir(tmp_path)
    camera = {"obs": "depth", "image_size": 48}
    collect(CollectConfig(policy="random", episodes=60, seed=0, env_options=camera), run)
    collect(CollectConfig(policy="scripted", episodes=20, seed=100, env_options=camera), run)
    mix(MixConfig(soa="random", expert="scripted", ratio="2:1"), run)
    steps = 1000  # as long as the state test, with its bounds
    # The running-mean rule, with which this bound was set (the quantile rule's expert budget
    # gives fewer expert batches in a run this short).
    result = train(TrainConfig(dataset="mix", sampler="uges", threshold="running-mean", steps=steps, seed=0,
                               n_critics=2, n_quantiles=16,
                               hidden=[64], batch_size=32, alpha=4.0, lr=1e-3, target_update_interval=100,
                               eval_every=0, eval_episodes=20, checkpoint_every=steps, log_every=100), run)
    start, end = result.first_eval["success_rate"], result.final_eval["success_rate"]
    # as in the state test: an untrained greedy policy almost never reaches the monolith
    # (this run: 0.0 -> 0.8 after 1,000 steps)
    assert end >= start + 0.4, (start, end)
    assert end >= 0.7, (start, end)


class NoisySwingUp:
    """Pendulum-v1 behaviour policy: energy pumping, PD control near the top, Gaussian noise.

    Noise of 1.0 (half the torque range) keeps the data diverse: the controller alone
    returns about -150, its noisy version about -175, an untrained actor about -1,500.
    """

    def __init__(self, noise: float):
        self.noise = noise
        self.rng = np.random.default_rng(0)

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs):
        cos, sin, vel = obs
        if cos > 0.85:
            u = -(8.0 * np.arctan2(sin, cos) + 1.5 * vel)
        else:
            energy = 0.5 * vel * vel + 15.0 * (cos - 1.0)  # 0 at rest upright
            u = 2.0 * np.sign(vel) if energy < 0 else -0.5 * vel
        return np.clip(np.array([u + self.noise * self.rng.normal()], dtype=np.float32), -2.0, 2.0)


def test_short_cql_sac_run_on_pendulum_beats_its_start(tmp_path, one_thread):
    env = gym.make("Pendulum-v1")
    try:
        episodes = list(collect_episodes(env, NoisySwingUp(1.0), seed=0, source="soa", success_rule=SuccessRule(),
                                         episodes=30))
        run = RunDir(tmp_path)
        write_dataset(run.dataset_path("swing"), episodes, observation_space=env.observation_space,
                      action_space=env.action_space, env_spec=env.spec, algorithm_name="swing-up",
                      description="noisy swing-up controller", author="tests")
    finally:
        env.close()
    result = train(TrainConfig(dataset="swing", sampler="naive", steps=2000, seed=0, n_critics=2, hidden=[64, 64],
                               batch_size=64, gamma=0.95, lr=1e-3, actor_lr=1e-3, eval_every=500,
                               eval_episodes=5, checkpoint_every=2000, log_every=500), run)
    assert result.path.joinpath("config.json").exists()
    evals = [r["return_mean"] for r in read_metrics(result.path / "metrics.jsonl") if r["kind"] == "eval"]
    start, end = evals[0], evals[-1]
    # untrained: the pendulum hangs, about -1,500; the behaviour data returns about -175
    assert max(evals[1:]) >= start + 600, evals
    assert end >= start + 300, evals
