"""Online SAC: replay rows, the reference and the SOA's band rule on hand-made histories, a tiny real training."""

import json

import numpy as np
import pytest
import torch

import uges_cli.agents.sac_online as sac_online
from uges_cli.agents.replay import ReplayBuffer
from uges_cli.agents.sac_agent import AGENT_JSON, load_sac_agent, resolve_reference, select_soa
from uges_cli.agents.sac_online import SACAgentConfig, train_sac
from uges_cli.envs.make import make_env
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout.policies import SACPolicy, make_policy

RANDOM = {"return_mean": -100.0, "means": "uniformly random actions, 10 episodes"}
EXPERT = {"step": 10_000, "confirm_return": 300.0, "confirm_episodes": 10}


def tiny(**kw) -> SACAgentConfig:
    """600 env steps of a small SAC on HalfCheetah with 100-step episodes: about a second on one core."""
    base = dict(env="HalfCheetah-v5", env_options={"max_episode_steps": 100}, agent_steps=600, start_steps=200,
                eval_every=200, eval_episodes=2, confirm_episodes=2, random_episodes=2, hidden_sizes=(32, 32),
                batch_size=64, log_every=200)
    base.update(kw)
    return SACAgentConfig(**base)


# --------------------------------------------------------------------------- replay


def test_replay_buffer_rows_batches_and_ring():
    buf = ReplayBuffer(capacity=4, obs_shape=(3,), obs_dtype=np.float32, action_shape=(2,), action_dtype=np.float32)
    for i in range(6):  # wraps: rows hold transitions 4, 5, 2, 3
        buf.add(np.full(3, i), np.full(2, -i), float(i), np.full(3, i + 0.5), terminated=i == 5)
    assert len(buf) == 4 and buf.pos == 2
    batch = buf.sample(64, np.random.default_rng(0))
    assert batch["obs"].shape == (64, 3) and batch["actions"].shape == (64, 2) and batch["rewards"].shape == (64,)
    assert all(t.dtype == torch.float32 for t in batch.values())
    i = batch["rewards"]
    assert set(i.tolist()) == {2.0, 3.0, 4.0, 5.0}
    torch.testing.assert_close(batch["obs"][:, 0], i)
    torch.testing.assert_close(batch["actions"][:, 1], -i)
    torch.testing.assert_close(batch["next_obs"][:, 2], i + 0.5)
    torch.testing.assert_close(batch["terminated"], (i == 5).float())


# --------------------------------------------------------------------------- reference


def test_reference_from_optimal_or_from_the_expert():
    given = resolve_reference(RANDOM, EXPERT, optimal=400.0)
    assert given.ref_return == 400.0 and given.ref_given and "--optimal" in given.ref_means
    assert given.share(-100.0) == 0.0 and given.share(400.0) == 1.0 and given.share(150.0) == pytest.approx(0.5)
    measured = resolve_reference(RANDOM, EXPERT, optimal=None)
    assert measured.ref_return == 300.0 and not measured.ref_given
    assert "trained expert" in measured.ref_means and "10,000" in measured.ref_means
    d = measured.describe()
    assert d["R_random"] == -100.0 and d["R_ref"] == 300.0 and "(R - R_random) / (R_ref - R_random)" in d["share"]


def test_reference_must_lie_above_random():
    with pytest.raises(UsageError, match="must be above the random policy's mean return -100.0"):
        resolve_reference(RANDOM, EXPERT, optimal=-150.0)
    with pytest.raises(UgesError, match="not above the random policy's -100.0.*--agent-steps"):
        resolve_reference(RANDOM, {**EXPERT, "confirm_return": -120.0}, optimal=None)


# --------------------------------------------------------------------------- the band rule


def snaps(*shares):
    """Snapshots at steps 1000, 2000, ... whose evaluated share (random 0, ref 100) is ``shares``."""
    return [{"step": 1000 * (i + 1), "file": f"snapshots/{1000 * (i + 1):07d}.pt", "return_mean": 100.0 * s}
            for i, s in enumerate(shares)]


REF = resolve_reference({"return_mean": 0.0, "means": "random"}, None, optimal=100.0)


def test_the_earliest_confirmed_snapshot_in_the_band_is_the_soa():
    history = snaps(0.1, 0.3, 0.62, 0.7, 0.9, 1.0)
    confirms = []

    def confirm(s):
        confirms.append(s["step"])
        return s["return_mean"] + 1.0

    sel = select_soa(history, REF, 0.6, 0.15, confirm)
    assert confirms == [3000]  # the earliest in-band one, confirmed, and no other evaluated
    assert sel["chosen"]["step"] == 3000 and sel["chosen"]["eval_share"] == pytest.approx(0.62)
    assert sel["chosen"]["confirm_share"] == pytest.approx(0.63) and sel["band"] == [0.6, 0.75]
    assert sel["reference"]["R_ref"] == 100.0 and sel["role"] == "soa"


def test_an_unconfirmed_snapshot_is_skipped():
    history = snaps(0.3, 0.62, 0.7, 0.9)
    sel = select_soa(history, REF, 0.6, 0.15, lambda s: 50.0 if s["step"] == 2000 else s["return_mean"])
    assert [t["step"] for t in sel["tried"]] == [2000, 3000]
    assert not sel["tried"][0]["accepted"] and sel["chosen"]["step"] == 3000


@pytest.mark.parametrize("shares, confirm, message", [
    ((0.1, 0.2, 0.4), None, "best snapshot reached share 0.40 (step 3,000 of 3,000), below the band; train longer"),
    ((0.9, 0.95, 1.0), None, "every snapshot is above the band (the first, step 1,000, at 0.90); raise --target"),
    ((0.2, 0.3, 0.9, 1.0), None, "jumped over the band from 0.30 (step 2,000) to 0.90 (step 3,000)"),
    ((0.3, 0.65, 0.9), 10.0, "not confirmed on fresh episodes (step 2,000: 0.65 -> 0.10)"),
])
def test_no_snapshot_in_the_band_is_one_line_saying_what_to_change(shares, confirm, message):
    with pytest.raises(UgesError) as exc:
        select_soa(snaps(*shares), REF, 0.6, 0.15, lambda s: confirm if confirm is not None else s["return_mean"],
                   where="the SAC agent in runs/x/agents/sac")
    text = str(exc.value)
    assert message in text and "\n" not in text
    assert text.startswith("no snapshot of the SAC agent in runs/x/agents/sac is in the band 0.60..0.75")


# --------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny SAC training on HalfCheetah-v5, recording what goes into the replay buffer."""
    stored = []

    class Recording(ReplayBuffer):
        def add(self, obs, action, reward, next_obs, terminated, truncated=False):
            stored.append((np.array(action), bool(terminated)))
            super().add(obs, action, reward, next_obs, terminated, truncated)

    mp = pytest.MonkeyPatch()
    mp.setattr(sac_online, "ReplayBuffer", Recording)
    records = []
    n = torch.get_num_threads()
    try:
        agent = train_sac(tiny(seed=5), tmp_path_factory.mktemp("agents") / "sac", on_progress=records.append)
    finally:
        mp.undo()
    assert torch.get_num_threads() == n  # restored
    return agent, stored, records


def test_training_writes_snapshots_history_and_expert(trained):
    agent, stored, records = trained
    m = json.loads((agent.dir / AGENT_JSON).read_text())
    assert m["env_id"] == "HalfCheetah-v5" and m["env_options"] == {"max_episode_steps": 100}
    assert m["seed"] == 5 and m["agent_steps"] == 600 and m["obs_dim"] == 17 and m["act_dim"] == 6
    assert m["sac_config"]["conservative_weight"] == 0.0 and m["sac_config"]["soft_q_backup"] is True
    assert m["training_config"]["start_steps"] == 200 and m["training_config"]["eval_every"] == 200
    # no snapshot of the untrained policy at step 200 (learning starts there); the last one is the expert
    assert [s["step"] for s in m["snapshots"]] == [400, 600]
    for s in m["snapshots"]:
        state = torch.load(agent.dir / s["file"], weights_only=True)
        assert state["format"] == "uges-sac-snapshot" and state["step"] == s["step"]
        assert state["return_mean"] == s["return_mean"] and state["policy"]["obs_dim"] == 17
    assert m["expert"]["step"] == 600 and m["expert"]["confirm_episodes"] == 2
    assert m["random"]["episodes"] == 2 and m["random"]["return_mean"] < m["expert"]["confirm_return"]
    # doing nothing on the same confirmation episodes: HalfCheetah's reward is its forward speed, about 0 standing
    assert m["still"]["episodes"] == 2 and m["still"]["seed"] == m["expert"]["confirm_seed"]
    assert abs(m["still"]["return_mean"]) < 5.0
    kinds = [r["kind"] for r in records]
    assert kinds[0] == "start" and records[0]["agent"] == "sac" and records[0]["band"] is None
    assert kinds.count("eval") == 2 and kinds.count("train") == 3 and "random" in kinds
    assert (agent.dir / "metrics.jsonl").read_text().count("\n") == len(records)
    # every env step stored once; 100-step episodes end by truncation, never stored as terminal
    assert len(stored) == 600 and not any(t for _, t in stored)
    acts = np.stack([a for a, _ in stored])
    assert acts.dtype == np.float32 and np.all(np.abs(acts) <= 1.0)


def test_same_seed_same_snapshots(trained, tmp_path):
    agent, _, _ = trained
    again = train_sac(tiny(seed=5), tmp_path / "sac")
    assert [s["return_mean"] for s in again.snapshots] == [s["return_mean"] for s in agent.snapshots]
    assert again.meta["expert"]["confirm_return"] == agent.meta["expert"]["confirm_return"]
    a = torch.load(agent.dir / agent.snapshots[-1]["file"], weights_only=True)["policy"]["actor"]
    b = torch.load(again.dir / again.snapshots[-1]["file"], weights_only=True)["policy"]["actor"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = train_sac(tiny(seed=6, agent_steps=400), tmp_path / "other")
    assert other.snapshots[0]["return_mean"] != agent.snapshots[0]["return_mean"]


def test_loaded_agent_chooses_soa_and_checks_envs(trained):
    agent, _, _ = trained
    loaded = load_sac_agent(agent.dir / AGENT_JSON)
    assert loaded.snapshots == agent.snapshots
    first = loaded.snapshots[0]
    # an --optimal that puts the first snapshot at share 0.675, the middle of 0.6..0.75
    r0 = loaded.meta["random"]["return_mean"]
    ref = loaded.reference(r0 + (first["return_mean"] - r0) / 0.675)
    sel = loaded.choose_soa(0.6, reference=ref)
    assert sel["chosen"]["step"] == first["step"] and sel["confirm_episodes"] == 2
    assert 0.6 <= sel["chosen"]["confirm_share"] <= 0.75
    env = make_env("HalfCheetah-v5", max_episode_steps=100)
    loaded.check_env(env)
    ant = make_env("Ant-v5")
    with pytest.raises(UgesError, match="trained on HalfCheetah-v5, not on Ant-v5"):
        loaded.check_env(ant)
    ant.close()
    assert loaded.mismatch({"env_id": "HalfCheetah-v5", "env_options": {"max_episode_steps": 100}, "seed": 5,
                            "agent_steps": 600}) == []
    assert loaded.mismatch({"env_id": "HalfCheetah-v5", "env_options": {"max_episode_steps": 100}, "seed": 1,
                            "agent_steps": 9}) == ["--seed 5 there, 1 now", "--agent-steps 600 there, 9 now"]
    # acting: stochastic, each episode's draws from its own seed, batched or not
    policy = make_policy("expert", env, agent=loaded.actor(first["step"]))
    assert isinstance(policy, SACPolicy)
    obs = np.stack([env.reset(seed=s)[0] for s in (1, 2, 3)])
    batched = policy.act_batch(obs, [np.random.default_rng(s) for s in (7, 8, 9)])
    policy.reset(8)
    single = policy(obs[1])
    assert batched.dtype == np.float32 and batched.shape == (3, 6)
    np.testing.assert_allclose(single, batched[1], atol=1e-6)
    assert not np.allclose(batched[0], batched[1])
    mean = policy.actor.deterministic(obs)
    assert not np.allclose(mean, batched)
    env.close()


def test_refusals(trained, tmp_path):
    agent, _, _ = trained
    with pytest.raises(UgesError, match="exists already"):
        train_sac(tiny(), agent.dir)
    with pytest.raises(UsageError, match="continuous"):
        train_sac(tiny(env="uges/Monolith-v0", env_options={}), tmp_path / "m")
    assert not (tmp_path / "m").exists()
    # an --optimal below the random policy's return fails before any training
    with pytest.raises(UsageError, match="must be above the random policy's"):
        train_sac(tiny(), tmp_path / "low", optimal=-1e9)
    assert not (tmp_path / "low").exists() and not list(tmp_path.iterdir())  # no temporary folder either
    with pytest.raises(UsageError, match="must exceed the 200 random start steps"):
        train_sac(tiny(agent_steps=200), tmp_path / "short")
    with pytest.raises(UgesError, match="no SAC agent at"):
        load_sac_agent(tmp_path)


# --------------------------------------------------------------------------- resuming

TIMINGS = ("env_steps_per_s", "seconds")


def _untimed(path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in TIMINGS}
            for line in path.read_text().splitlines()]


def test_a_stopped_training_resumes_to_the_same_agent(trained, tmp_path, monkeypatch):
    """Saved at the first episode end after 250 env steps (step 300), stopped mid-episode at 450, resumed."""
    agent, _, _ = trained
    real_after_step = sac_online._SACTrainer.after_step

    def stop_at_450(self):
        if self.step == 450:
            raise KeyboardInterrupt
        return real_after_step(self)

    monkeypatch.setattr(sac_online._SACTrainer, "after_step", stop_at_450)
    folder = tmp_path / "sac"
    with pytest.raises(KeyboardInterrupt):
        train_sac(tiny(seed=5, checkpoint_every=250), folder)
    saved = torch.load(folder / sac_online.TRAINING_FILE, weights_only=True)
    assert saved["step"] == 300 and saved["buffer"]["size"] == 300 and saved["episode"] == 3
    assert not (folder / AGENT_JSON).exists()
    monkeypatch.setattr(sac_online._SACTrainer, "after_step", real_after_step)
    records = []
    again = train_sac(tiny(seed=5, checkpoint_every=500, threads=1), folder,
                      on_progress=records.append)
    assert records[0]["kind"] == "start" and records[0]["resumed"] is True and records[0]["step"] == 300
    assert not (folder / sac_online.TRAINING_FILE).exists()
    for a, b in zip(agent.snapshots, again.snapshots, strict=True):
        assert a["step"] == b["step"] and a["return_mean"] == b["return_mean"]
        pa = torch.load(agent.dir / a["file"], weights_only=True)["policy"]["actor"]
        pb = torch.load(again.dir / b["file"], weights_only=True)["policy"]["actor"]
        assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert again.meta["expert"] == agent.meta["expert"] and again.meta["random"] == agent.meta["random"]
    assert _untimed(folder / "metrics.jsonl") == _untimed(agent.dir / "metrics.jsonl")


def test_a_training_of_other_options_or_a_foreign_folder_is_not_taken_over(tmp_path, monkeypatch):
    monkeypatch.setattr(sac_online._SACTrainer, "after_step",
                        lambda self: (_ for _ in ()).throw(KeyboardInterrupt) if self.step == 350 else None)
    folder = tmp_path / "sac"
    with pytest.raises(KeyboardInterrupt):
        train_sac(tiny(seed=5, checkpoint_every=100), folder)
    assert (folder / sac_online.TRAINING_FILE).exists()
    before = (folder / sac_online.TRAINING_FILE).read_bytes()
    with pytest.raises(UgesError, match=r"unfinished SAC training of other options \(seed: 5 there, 6 now\)"):
        train_sac(tiny(seed=6, checkpoint_every=100), folder)
    assert (folder / sac_online.TRAINING_FILE).read_bytes() == before  # nothing lost
    state = torch.load(folder / sac_online.TRAINING_FILE, weights_only=True)
    del state["learner"]["critic"]
    torch.save(state, folder / sac_online.TRAINING_FILE)
    with pytest.raises(UgesError, match=r"SAC training state .* does not restore \(KeyError"):
        train_sac(tiny(seed=5, checkpoint_every=100), folder)
    (folder / sac_online.TRAINING_FILE).write_bytes(b"not a checkpoint")
    with pytest.raises(UgesError, match="SAC training state"):
        train_sac(tiny(seed=5), folder)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(UgesError, match=r"holds no SAC agent .* other files \(mine.txt\)"):
        train_sac(tiny(), other)
    assert (other / "mine.txt").read_text() == "keep"
