"""Bad data is refused at the door, naming the dataset, the episode, the field and the step."""

import numpy as np
import pytest
from gymnasium import spaces

from uges_cli.data.episodes import Episode, InvalidEpisode
from uges_cli.data.validate import InvalidDataset, check_all, check_episode, checked, episode_problem
from uges_cli.errors import UgesError

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
PIXELS = spaces.Box(0, 255, (4, 4, 3), np.uint8)
DISCRETE = spaces.Discrete(5)
BOX = spaces.Box(-1.0, 1.0, (2,), np.float32)


def _ep(T=4, obs=None, actions=None, rewards=None, obs_shape=(3,), act_shape=()):
    rng = np.random.default_rng(0)
    return Episode(
        observations=rng.normal(size=(T + 1, *obs_shape)).astype(np.float32) if obs is None else obs,
        actions=(rng.integers(0, 5, size=T) if not act_shape else rng.uniform(-1, 1, (T, *act_shape)).astype(np.float32))
        if actions is None else actions,
        rewards=np.zeros(T) if rewards is None else rewards,
        terminations=np.r_[np.zeros(T - 1, bool), True] if T else np.zeros(0, bool),
        truncations=np.zeros(T, bool),
        source="scripted",
        success=True,
    )


def _refused(ep, obs_space=OBS, act_space=DISCRETE, index=3):
    with pytest.raises(InvalidDataset) as info:
        check_episode(ep, index, obs_space, act_space, "dataset soa-v0")
    msg = str(info.value)
    assert msg.startswith(f"dataset soa-v0: episode {index}") and "\n" not in msg
    assert info.value.exit_code == 1
    return msg


def test_good_episodes_pass_unchanged():
    ep = _ep()
    assert check_episode(ep, 0, OBS, DISCRETE, "d") is ep
    assert episode_problem(_ep(act_shape=(2,)), OBS, BOX) is None
    pix = _ep(obs=np.zeros((5, 4, 4, 3), np.uint8))
    assert episode_problem(pix, PIXELS, DISCRETE) is None
    # float64 observations for a float32 space are fine (same kind), as are int32 actions
    assert episode_problem(_ep(obs=np.zeros((5, 3))), OBS, DISCRETE) is None
    assert episode_problem(_ep(actions=np.array([0, 1, 4, 2], np.int32)), OBS, DISCRETE) is None


@pytest.mark.parametrize("bad,shown", [(7, "7"), (-1, "-1"), (5, "5")])
def test_discrete_actions_outside_the_space(bad, shown):
    actions = np.array([0, 1, bad, 2])
    msg = _refused(_ep(actions=actions))
    assert f"actions hold {shown} at step 2, outside Discrete(5) (0..4)" in msg


def test_discrete_start_is_honoured():
    space = spaces.Discrete(3, start=-1)
    assert episode_problem(_ep(actions=np.array([-1, 0, 1, 1])), OBS, space) is None
    assert "outside" in _refused(_ep(actions=np.array([-1, 0, 2, 1])), act_space=space)


def test_discrete_actions_must_be_integers():
    assert "needs integers" in _refused(_ep(actions=np.array([0.0, 1.5, 2.0, 1.0])))
    assert episode_problem(_ep(actions=np.array([0.0, 1.0, 2.0, 1.0])), OBS, DISCRETE) is None
    assert "needs one integer per step" in _refused(_ep(actions=np.zeros((4, 2), np.int64)))


def test_box_actions_out_of_bounds_and_shape():
    acts = np.zeros((4, 2), np.float32)
    acts[1, 1] = 1.5
    assert "actions hold 1.5 (component 1) at step 1, outside the action space bounds [-1, 1]" in _refused(
        _ep(actions=acts), act_space=BOX)
    acts = np.full((4, 2), 1.0 + 1e-8)  # float64 round trip of the bound: allowed
    assert episode_problem(_ep(actions=acts), OBS, BOX) is None
    assert "actions have shape (3,)" in _refused(_ep(actions=np.zeros((4, 3), np.float32)), act_space=BOX)


@pytest.mark.parametrize("field,value", [("observations", np.nan), ("observations", np.inf),
                                         ("actions", np.nan), ("rewards", np.nan), ("rewards", -np.inf)])
def test_non_finite_values(field, value):
    if field == "actions":
        acts = np.zeros((4, 2), np.float32)
        acts[2, 0] = value
        msg = _refused(_ep(actions=acts), act_space=BOX)
        assert "actions hold nan at step 2" in msg
        return
    ep = _ep()
    arr = getattr(ep, field).astype(np.float64)
    arr.reshape(len(arr), -1)[1, 0] = value
    setattr(ep, field, arr)
    msg = _refused(ep)
    assert f"{field} hold {value} at step 1 (uges uses only finite data)" in msg


def test_nan_discrete_action_as_float():
    assert "actions hold nan at step 0" in _refused(_ep(actions=np.array([np.nan, 1, 2, 3])))


def test_zero_length_episode():
    ep = Episode(np.zeros((1, 3), np.float32), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool),
                 np.zeros(0, bool), "x", False)
    assert _refused(ep).endswith("episode 3 has no steps (0 actions)")


def test_observation_count_must_be_actions_plus_one():
    with pytest.raises(InvalidEpisode) as info:
        Episode(np.zeros((4, 3)), np.zeros(4, np.int64), np.zeros(4), np.zeros(4, bool), np.zeros(4, bool), "x", False)
    assert info.value.problem == "has 4 observations for 4 actions (needs 5: one after the last step)"
    assert isinstance(info.value, ValueError) and isinstance(info.value, UgesError)
    # Built past the constructor (arrays swapped later), the validator says the same.
    ep = _ep()
    ep.observations = ep.observations[:-1]
    assert "episode 3 has 4 observations for 4 actions" in _refused(ep)
    ep = _ep()
    ep.rewards = ep.rewards[:-1]
    assert "has 3 rewards for 4 actions" in _refused(ep)


def test_observation_shape_and_dtype_against_the_space():
    assert "observations have shape (4,), the observation space" in _refused(_ep(obs_shape=(4,)))
    assert "observations have dtype float32" in _refused(_ep(obs=np.zeros((5, 4, 4, 3), np.float32)),
                                                         obs_space=PIXELS)
    assert "observations have dtype <U1" in _refused(_ep(obs=np.array([["a"] * 3] * 5)))


def test_flags_and_rewards_shapes():
    ep = _ep()
    ep.rewards = np.zeros((4, 2))
    assert "rewards have shape (4, 2)" in _refused(ep)
    ep = _ep()
    ep.terminations = np.array([0, 2, 0, 1])
    assert "terminations hold 2 at step 1" in _refused(ep)


def test_dataset_without_episodes_and_streaming():
    with pytest.raises(InvalidDataset, match="^dataset mix-v0 has no episodes$"):
        check_all([], OBS, DISCRETE, "dataset mix-v0")
    good = [_ep(), _ep()]
    assert check_all(good, OBS, DISCRETE, "d") == 2
    bad = good + [_ep(actions=np.array([0, 9, 0, 0]))]
    seen = []
    with pytest.raises(InvalidDataset, match="episode 2: actions hold 9 at step 1"):
        for ep in checked(iter(bad), OBS, DISCRETE, "dataset x"):
            seen.append(ep)
    assert len(seen) == 2  # streamed: the good ones went through before the bad one was met

