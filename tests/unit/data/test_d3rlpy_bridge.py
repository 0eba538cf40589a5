"""The d3rlpy bridge: each row pairs an observation with the action taken in it, without d3rlpy.

Against d3rlpy itself: ``tests/d3rlpy/`` (d3rlpy 2.8 pins gymnasium 1.0.0, so it is not in
the ``test`` extra; ``.ci/run`` runs that folder in a venv of its own).
"""


import gymnasium as gym
import numpy as np
import pytest
from conftest import make_episode, write_synthetic
from d3rlpy_fixtures import minari_episodes

from uges_cli.data.d3rlpy_bridge import d3rlpy_arrays, to_d3rlpy
from uges_cli.data.episodes import Episode
from uges_cli.data.minari_write import write_dataset
from uges_cli.errors import UgesError


def test_each_row_pairs_an_observation_with_the_action_taken_in_it(mix_run):
    path = mix_run / "datasets" / "mix-v0"
    a = d3rlpy_arrays(path)
    eps = minari_episodes(path)
    assert len(eps) > 3 and len(a.actions) == sum(len(e.actions) for e in eps)
    assert a.discrete and a.action_size == 4 and a.observations.dtype == np.float32
    for k, ep in enumerate(eps):
        rows = np.flatnonzero(a.episode == k)
        np.testing.assert_array_equal(a.observations[rows], ep.observations[:-1])  # the T before each action
        np.testing.assert_array_equal(a.actions[rows], ep.actions)
        np.testing.assert_array_equal(a.rewards[rows, 0], ep.rewards.astype(np.float32))
        ends = a.terminals[rows] + a.timeouts[rows]
        assert ends[-1] == 1 and not ends[:-1].any()  # one boundary, at the episode's last step
        assert a.terminals[rows][-1] == float(ep.terminations[-1])
    assert int((a.terminals + a.timeouts).sum()) == len(eps)


def test_an_episode_cut_without_a_flag_still_ends_at_its_last_step(tmp_path, rng):
    cut = make_episode(rng, 4, terminated=False)
    cut.truncations[:] = False  # a collector stopped it: neither flag, as Minari allows
    eps = [make_episode(rng, 3), cut, make_episode(rng, 5, terminated=False)]
    write_synthetic(tmp_path / "cut-v0", eps)
    a = d3rlpy_arrays(tmp_path / "cut-v0")
    np.testing.assert_array_equal(a.terminals, [0, 0, 1] + [0] * 4 + [0] * 5)
    np.testing.assert_array_equal(a.timeouts, [0, 0, 0] + [0, 0, 0, 1] + [0, 0, 0, 0, 1])


def test_continuous_actions_keep_their_dimension(tmp_path, rng):
    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    act_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def episode(t):
        return Episode(rng.normal(size=(t + 1, 3)), rng.uniform(-1, 1, (t, 2)).astype(np.float32), np.ones(t),
                       np.zeros(t, bool), np.r_[np.zeros(t - 1, bool), True], "expert", None)

    write_dataset(tmp_path / "box-v0", [episode(4), episode(2)], observation_space=obs_space,
                  action_space=act_space, env_spec=None, algorithm_name="expert", description="test")
    a = d3rlpy_arrays(tmp_path / "box-v0")
    assert not a.discrete and a.action_size == 2
    assert a.actions.shape == (6, 2) and a.actions.dtype == np.float32 and a.observations.dtype == np.float32


def test_a_missing_d3rlpy_or_dataset_is_one_line(mix_run, monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # import d3rlpy now raises ImportError
    with pytest.raises(UgesError, match=r"^the d3rlpy bridge needs d3rlpy: pip install 'uges\[d3rlpy\]'$"):
        to_d3rlpy(mix_run / "datasets" / "mix-v0")
    with pytest.raises(UgesError, match="no dataset at"):
        d3rlpy_arrays(tmp_path / "nothing-v0")


def test_nan_rewards_are_refused_as_training_refuses_them(tmp_path, rng):
    bad = make_episode(rng, 4)
    bad.rewards[2] = np.nan
    write_synthetic(tmp_path / "nan-v0", [make_episode(rng, 3), bad])
    with pytest.raises(UgesError, match="episode 1.*rewards"):
        d3rlpy_arrays(tmp_path / "nan-v0")
