"""Behaviour cloning learns the data's policy (discrete and continuous) and resumes exactly."""

from __future__ import annotations

import numpy as np
import torch

from uges_cli.algos.bc import BCConfig, BehaviourCloning


def _discrete_batch(rng, n=64):
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    actions = (obs[:, 0] > 0).astype(np.int64) + 2 * (obs[:, 1] > 0)  # 4 actions from two signs
    return {"obs": torch.as_tensor(obs), "actions": torch.as_tensor(actions)}


def _continuous_batch(rng, n=64):
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    actions = np.clip(np.stack([obs[:, 0], -obs[:, 1]], axis=1), -1, 1) * 2.0  # env units in [-2, 2]
    return {"obs": torch.as_tensor(obs), "actions": torch.as_tensor(actions.astype(np.float32))}


def test_discrete_bc_learns_the_data_policy():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    bc = BehaviourCloning(4, n_actions=4, config=BCConfig(hidden_sizes=(32,), lr=1e-2))
    test = _discrete_batch(np.random.default_rng(99), 500)
    before = (bc.act(test["obs"]) == test["actions"]).float().mean().item()
    for _ in range(300):
        m = bc.update(_discrete_batch(rng))
    after = (bc.act(test["obs"]) == test["actions"]).float().mean().item()
    assert before < 0.5 and after > 0.9, (before, after)
    assert set(m) == {"loss", "accuracy", "sigma"} and m["sigma"] == 0.0


def test_continuous_bc_learns_the_data_policy_in_env_units():
    rng = np.random.default_rng(1)
    bc = BehaviourCloning(3, low=[-2.0, -2.0], high=[2.0, 2.0], config=BCConfig(hidden_sizes=(32,), lr=1e-2))
    test = _continuous_batch(np.random.default_rng(98), 500)
    err = lambda: float(((bc.act(test["obs"]) - test["actions"]) ** 2).mean())  # noqa: E731
    before = err()
    for _ in range(300):
        bc.update(_continuous_batch(rng))
    assert err() < 0.1 * before
    assert bc.act(test["obs"]).abs().max() <= 2.0  # inside the Box


def test_bc_resumes_from_its_state_exactly():
    rng = np.random.default_rng(2)
    batches = [_discrete_batch(rng) for _ in range(6)]
    a = BehaviourCloning(4, n_actions=4, config=BCConfig(hidden_sizes=(16,), seed=3))
    for b in batches:
        a.update(b)
    b_ = BehaviourCloning(4, n_actions=4, config=BCConfig(hidden_sizes=(16,), seed=3))
    for b in batches[:3]:
        b_.update(b)
    c = BehaviourCloning(4, n_actions=4, config=BCConfig(hidden_sizes=(16,), seed=3))
    c.load_state_dict(b_.state_dict())
    for b in batches[3:]:
        c.update(b)
    for (k, x), (_, y) in zip(a.policy.state_dict().items(), c.policy.state_dict().items()):
        assert torch.equal(x, y), k
    assert c.num_updates == 6
