"""The sub-optimal agent: n-step replay, epsilon schedule, real training on Monolith ``state``, resume, agent files."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from uges_cli.agents.qrdqn_agent import AGENT_FILE, load_agent
from uges_cli.agents.qrdqn_online import CONFIG_FILE, TRAINING_FILE, LinearEpsilon, SOAConfig, train_soa
from uges_cli.agents.replay import ReplayBuffer
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout.core import SuccessRule, collect_episodes
from uges_cli.rollout.evaluation import evaluate
from uges_cli.rollout.policies import RandomPolicy, SOAPolicy, make_policy

ENV = "uges/Monolith-v0"
#: Fixed test evaluation set, apart from the training's own evaluation seeds.
TEST_EVAL_SEED = 777


def tiny_config(**kw) -> SOAConfig:
    """A small QR-DQN that learns Monolith ``state`` in a few thousand steps on 2 cores."""
    base = dict(n_quantiles=16, hidden_sizes=(64, 64), batch_size=64, update_every=2, learning_starts=500,
                buffer_size=10_000, target_update_interval=100, exploration_steps=2_000, min_updates=50,
                eval_every=500, snapshots_per_eval=4, eval_episodes=50, confirm_episodes=50,
                target=0.6, tolerance=0.4, agent_steps=20_000, checkpoint_every=500, log_every=250)
    base.update(kw)
    return SOAConfig(**base)


# --------------------------------------------------------------------------- replay


def test_nstep_replay_terminated_and_truncated_episodes():
    g = 0.5
    buf = ReplayBuffer(capacity=16, obs_shape=(1,), obs_dtype=np.float32, n_step=3, gamma=g)
    obs = [np.array([float(i)], np.float32) for i in range(10)]
    # episode A: 4 steps, rewards 1, 2, 3, 4, terminated at the end
    for t in range(4):
        buf.add(obs[t], t % 4, float(t + 1), obs[t + 1], terminated=t == 3, truncated=False)
    assert len(buf) == 4
    np.testing.assert_allclose(buf.obs[:4, 0], [0, 1, 2, 3])
    np.testing.assert_allclose(buf.rewards[:4], [1 + g * 2 + g * g * 3, 2 + g * 3 + g * g * 4, 3 + g * 4, 4])
    np.testing.assert_allclose(buf.next_obs[:4, 0], [3, 4, 4, 4])
    np.testing.assert_allclose(buf.terminated[:4], [0, 1, 1, 1])
    np.testing.assert_allclose(buf.discount[:4], [g ** 3, g ** 3, g ** 2, g])
    np.testing.assert_array_equal(buf.actions[:4], [0, 1, 2, 3])
    # episode B: 2 steps cut by the time limit: bootstrap from the last obs with gamma^k
    buf.add(obs[5], 1, 0.0, obs[6], False, False)
    assert len(buf) == 4  # not 3 steps yet: nothing emitted
    buf.add(obs[6], 2, 1.0, obs[7], False, True)
    np.testing.assert_allclose(buf.rewards[4:6], [g * 1.0, 1.0])
    np.testing.assert_allclose(buf.next_obs[4:6, 0], [7, 7])
    np.testing.assert_allclose(buf.terminated[4:6], [0, 0])
    np.testing.assert_allclose(buf.discount[4:6], [g ** 2, g])
    batch = buf.sample(32, np.random.default_rng(0))
    assert batch["obs"].shape == (32, 1) and batch["actions"].dtype == torch.int64
    assert set(batch) == {"obs", "actions", "rewards", "next_obs", "terminated", "discount"}


def test_nstep_replay_ring_wraps_and_round_trips():
    buf = ReplayBuffer(capacity=5, obs_shape=(2,), obs_dtype=np.uint8, n_step=1, gamma=0.9)
    for t in range(7):
        buf.add(np.full(2, t, np.uint8), 0, float(t), np.full(2, t + 1, np.uint8), False, False)
    assert len(buf) == 5 and buf.pos == 2
    np.testing.assert_array_equal(buf.obs[:, 0], [5, 6, 2, 3, 4])  # the two oldest were overwritten
    other = ReplayBuffer(capacity=5, obs_shape=(2,), obs_dtype=np.uint8, n_step=1, gamma=0.9)
    other.load_state_dict(buf.state_dict())
    for k in ("obs", "next_obs", "rewards", "discount"):
        np.testing.assert_array_equal(getattr(other, k), getattr(buf, k))
    assert (other.pos, other.size) == (buf.pos, buf.size)


def test_linear_epsilon():
    eps = LinearEpsilon(1.0, 0.1, 100)
    assert eps(0) == 1.0 and math.isclose(eps(50), 0.55) and eps(100) == eps(10_000) == pytest.approx(0.1)


@pytest.mark.parametrize("target", [0.0, -0.1, 1.01, float("nan"), float("inf")])
def test_target_outside_unit_interval_is_a_usage_error(target, tmp_path):
    with pytest.raises(UsageError, match=r"--target must be a fraction of optimal in \(0, 1\]"):
        train_soa(tiny_config(target=target), tmp_path / "soa")
    assert not (tmp_path / "soa").exists()


def test_budget_runs_out_with_the_best_evaluation(tmp_path):
    cfg = tiny_config(agent_steps=600, eval_every=100, min_updates=10, target=1.0, tolerance=0.0)
    with pytest.raises(UgesError) as info:
        train_soa(cfg, tmp_path / "soa")
    msg = str(info.value)
    assert "budget of 600 env steps" in msg and "best evaluation" in msg and "--agent-steps" in msg
    assert "\n" not in msg
    assert (tmp_path / "soa" / TRAINING_FILE).is_file() and not (tmp_path / "soa" / AGENT_FILE).exists()
    # a larger budget continues from the saved state instead of starting again
    starts = []
    with pytest.raises(UgesError, match="budget of 700"):
        train_soa(tiny_config(agent_steps=700, eval_every=100, min_updates=10, target=1.0, tolerance=0.0),
                  tmp_path / "soa", on_progress=lambda r: starts.append(r) if r["kind"] == "start" else None)
    assert starts[0]["resumed"] and starts[0]["step"] == 600


def test_overshooting_starts_over_within_the_budget(tmp_path):
    # 50 evaluation episodes give multiples of 0.02, so the band 0.05..0.05 is never hit
    # and every evaluation overshoots it: after 2 the training starts over.
    cfg = tiny_config(target=0.05, tolerance=0.0, overshoot_patience=2, agent_steps=2_500, eval_every=250,
                      snapshots_per_eval=1)
    records = []
    with pytest.raises(UgesError, match=r"attempt\(s\) overshot it and started over") as info:
        train_soa(cfg, tmp_path / "soa", on_progress=records.append)
    assert "above the band" in str(info.value)
    restarts = [r for r in records if r["kind"] == "restart"]
    assert restarts and restarts[0]["attempt"] == 1
    evals = [r for r in records if r["kind"] == "eval" and r["attempt"] == 1]
    assert evals  # the fresh start trained (from an empty buffer) and was evaluated again


# --------------------------------------------------------------------------- real training


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Train the tiny SOA, interrupted by Ctrl-C at step 750 and resumed: (agent dir, result, records)."""
    d = tmp_path_factory.mktemp("soa") / "soa"
    records = []

    def stop_at_750(rec):
        records.append(rec)
        if rec["kind"] == "train" and rec["step"] == 750:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_soa(tiny_config(), d, on_progress=stop_at_750)
    state = torch.load(d / TRAINING_FILE, weights_only=True)
    assert state["step"] == 750 and state["buffer"]["size"] > 0
    result = train_soa(tiny_config(), d, on_progress=records.append)
    return d, result, records


def _success(act, n=100):
    return evaluate(act, ENV, {"obs": "state"}, n, seed=TEST_EVAL_SEED).success_rate


def test_training_beats_random_and_lands_in_the_band(trained):
    d, result, records = trained
    assert result.resumed and result.path == d / AGENT_FILE
    lo, hi = result.band
    assert (lo, hi) == pytest.approx((0.6, 1.0)) and lo <= result.measured_success <= hi
    assert result.optimal == 1.0 and "scripted" in result.optimal_means
    assert not (d / TRAINING_FILE).exists()  # dropped once the agent is saved
    # progress reports: steps, epsilon, evaluations; the resumed run starts at 750
    starts = [r for r in records if r["kind"] == "start"]
    assert [s["resumed"] for s in starts] == [False, True] and starts[1]["step"] == 750
    assert any(r["kind"] == "eval" for r in records) and all("epsilon" in r for r in records if r["kind"] == "train")

    env = make_env(ENV, obs="state")
    rnd = RandomPolicy(env)
    rnd.reset(0)
    random_success = _success(lambda o: np.array([rnd(None) for _ in o]))
    agent = load_agent(d)
    soa_success = _success(lambda o: agent.act_batch(o, agent.rollout_epsilon, np.random.default_rng(0)))
    env.close()
    assert soa_success >= random_success + 0.25, (soa_success, random_success)


def test_agent_file_records_what_it_is(trained):
    d, result, _ = trained
    state = torch.load(d / AGENT_FILE, weights_only=True)  # plain tensors and containers only
    assert state["format"] == "uges-soa-agent" and state["env_id"] == ENV and state["obs_mode"] == "state"
    assert state["target"] == 0.6 and state["optimal"] == 1.0 and state["measured_success"] == result.measured_success
    assert state["obs_shape"] == [7] and set(state["learner"]) >= {"critic", "target", "optimizer"}
    cfg = json.loads((d / CONFIG_FILE).read_text())
    assert cfg["band"] == list(result.band) and cfg["history"] and "selection_rule" in cfg
    assert cfg["soa_config"]["n_quantiles"] == 16


def test_soa_policy_refuses_another_env_or_observation_mode(trained, tmp_path):
    d, _, _ = trained
    agent = load_agent(d)
    depth = make_env(ENV, obs="depth", image_size=48)
    with pytest.raises(UgesError, match="obs=state.*obs=depth") as info:
        make_policy("soa", depth, agent=agent)
    assert "\n" not in str(info.value)
    depth.close()
    cart = gym.make("CartPole-v1")
    with pytest.raises(UgesError, match="trained on uges/Monolith-v0.*not on CartPole-v1"):
        make_policy("soa", cart, agent=d)
    cart.close()
    state = make_env(ENV, obs="state")
    with pytest.raises(UsageError, match="needs a trained agent"):
        make_policy("soa", state)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(UgesError, match="not a readable agent file"):
        make_policy("soa", state, agent=junk)
    torch.save({"hello": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(UgesError, match="not a uges SOA agent file"):
        make_policy("soa", state, agent=tmp_path / "other.pt")
    with pytest.raises(UgesError, match="no agent at"):
        make_policy("soa", state, agent=tmp_path / "missing")
    state.close()


def test_lockstep_collection_equals_one_env(trained):
    d, _, _ = trained
    envs = [make_env(ENV, obs="state") for _ in range(4)]
    policy = make_policy("soa", envs[0], agent=d)
    rule = SuccessRule()
    one = list(collect_episodes(envs[0], policy, seed=5, source="soa", success_rule=rule, successful=6,
                                max_episodes=100))
    many = list(collect_episodes(envs, policy, seed=5, source="soa", success_rule=rule, successful=6,
                                          max_episodes=100))
    for e in envs:
        e.close()
    assert len(one) == len(many) and sum(e.success for e in many) == 6
    for a, b in zip(one, many):
        assert a.seed == b.seed and a.success == b.success
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.truncations, b.truncations)
    assert isinstance(policy, SOAPolicy) and policy.epsilon == pytest.approx(0.1)


def test_folded_head_acts_like_the_learner(trained):
    d, _, _ = trained
    agent = load_agent(d)
    fast = agent.folded_greedy()
    assert fast is not None
    states = np.concatenate([e.observations for e in collect_episodes(
        make_env(ENV, obs="state"), make_policy("random", make_env(ENV)), seed=3, source="random",
        success_rule=SuccessRule(), episodes=20)])
    np.testing.assert_array_equal(fast(states), agent.learner.act(torch.from_numpy(states)).numpy())


# --------------------------------------------------------------------------- the agent file's bytes


def _quick_config() -> SOAConfig:
    """A SOA accepted at its first evaluation: any mean return from 0.05 x optimal up is in the band."""
    return tiny_config(agent_steps=3_000, eval_every=300, min_updates=20, eval_episodes=20, confirm_episodes=20,
                       target=0.05, tolerance=0.95)


def test_same_seed_gives_a_byte_identical_agent_file(tmp_path):
    import hashlib
    import time

    a, b = tmp_path / "a", tmp_path / "b"
    train_soa(_quick_config(), a)
    time.sleep(0.05)  # another wall time for the second training, whatever the clock's resolution
    train_soa(_quick_config(), b)
    assert (a / AGENT_FILE).read_bytes() == (b / AGENT_FILE).read_bytes()
    assert hashlib.sha256((a / AGENT_FILE).read_bytes()).hexdigest() == hashlib.sha256(
        (b / AGENT_FILE).read_bytes()).hexdigest()
    # The clock's facts are in the sidecar, and the loaded agent still has them.
    state = torch.load(a / AGENT_FILE, weights_only=True)
    assert "train_seconds" not in state and "seconds" not in state
    side = json.loads((a / CONFIG_FILE).read_text())
    assert side["train_seconds"] > 0
    assert load_agent(a).meta["train_seconds"] == side["train_seconds"]


def test_an_older_agent_file_with_its_timings_inside_still_loads(tmp_path):
    from uges_cli.agents.prepare import prepare_soa_agent
    from uges_cli.config.collect import CollectConfig
    from uges_cli.run.run_dir import RunDir
    from uges_cli.storage.atomic import file_sha256

    new = tmp_path / "new"
    train_soa(_quick_config(), new)
    state = torch.load(new / AGENT_FILE, weights_only=True)
    old = tmp_path / "old"
    old.mkdir()
    torch.save({**state, "train_seconds": 12.5}, old / AGENT_FILE)  # as uges wrote it before, no sidecar
    agent = load_agent(old)
    assert agent.meta["train_seconds"] == 12.5 and agent.meta["measured_success"] == state["measured_success"]
    env = make_env(ENV, obs="state")
    try:
        _, facts, _ = prepare_soa_agent(CollectConfig(policy="soa", episodes=1, agent=str(old)),
                                        RunDir(tmp_path / "run"), env)
        assert facts["train_seconds"] == 12.5 and facts["sha256"] == file_sha256(old / AGENT_FILE)
        _, facts, _ = prepare_soa_agent(CollectConfig(policy="soa", episodes=1, agent=str(new)),
                                        RunDir(tmp_path / "run"), env)
        assert facts["train_seconds"] == json.loads((new / CONFIG_FILE).read_text())["train_seconds"]
    finally:
        env.close()
