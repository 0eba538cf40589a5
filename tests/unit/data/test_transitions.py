"""Episodes -> flat transitions, across episode boundaries."""

import numpy as np
import pytest
from conftest import make_episode

from uges_cli.data.transitions import flatten


def test_multi_episode_flattening_row_by_row(rng):
    eps = [
        make_episode(rng, 3, terminated=True, source="soa"),
        make_episode(rng, 1, terminated=False, source="human"),
        make_episode(rng, 2, terminated=True, source="soa"),
    ]
    # an episode the collector cut: neither terminated nor truncated at its end
    eps[2].terminations[:] = False
    t = flatten(eps)
    assert len(t) == 6
    rows = [(e, i) for e, ep in enumerate(eps) for i in range(ep.length)]
    for k, (e, i) in enumerate(rows):
        ep = eps[e]
        np.testing.assert_array_equal(t.obs[k], ep.observations[i])
        np.testing.assert_array_equal(t.next_obs[k], ep.observations[i + 1])
        assert t.actions[k] == ep.actions[i]
        assert t.rewards[k] == np.float32(ep.rewards[i])
        assert t.terminated[k] == float(ep.terminations[i])
        assert t.episode[k] == e
        last = i == ep.length - 1
        assert t.truncated[k] == float(last and not ep.terminations[i])
        assert t.source_names[t.source[k]] == ep.source
    # the last obs of one episode is never the obs of the next episode's first transition
    assert t.obs_index[3] == 4 and t.obs_index[4] == 6
    assert t.source_mask("human").tolist() == [False, False, False, True, False, False]
    assert t.source_mask("nobody").sum() == 0


def test_flatten_images_keeps_one_copy(rng):
    eps = [make_episode(rng, 4, obs_shape=(1, 8, 8), obs_dtype=np.uint8) for _ in range(3)]
    t = flatten(eps)
    assert t.observations.shape == (15, 1, 8, 8) and t.observations.dtype == np.uint8
    assert t.obs.shape == (12, 1, 8, 8)


def test_flatten_nothing_is_an_error():
    with pytest.raises(ValueError):
        flatten([])


def _read_back(tmp_path, eps, **kw):
    from conftest import write_synthetic

    from uges_cli.data.minari_read import open_dataset
    from uges_cli.data.transitions import read_transitions

    write_synthetic(tmp_path / "d-v0", eps, **kw)
    reader = open_dataset(tmp_path / "d-v0")
    return read_transitions(tmp_path / "d-v0" / "data" / "main_data.hdf5", reader.episode_metadata()), reader


@pytest.mark.parametrize("images", [False, True])
def test_reading_the_file_directly_gives_what_flatten_gives(tmp_path, rng, images):
    import gymnasium as gym

    kw = dict(obs_shape=(1, 8, 8), obs_dtype=np.uint8) if images else {}
    eps = [make_episode(rng, 3, source="soa", **kw), make_episode(rng, 1, terminated=False, source="human", **kw),
           make_episode(rng, 2, source="soa", **kw)]
    eps[2].terminations[:] = False  # cut by the collector: truncated must still be set there
    space = gym.spaces.Box(0, 255, (1, 8, 8), np.uint8) if images else None
    fast, reader = _read_back(tmp_path, eps, obs_space=space)
    ref = flatten(reader.iter_episodes())
    for k in ("observations", "obs_index", "actions", "rewards", "terminated", "truncated", "episode", "source"):
        a, b = getattr(ref, k), getattr(fast, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    assert fast.source_names == ref.source_names == ["soa", "human"]
    assert fast.truncated.tolist() == [0, 0, 0, 1, 0, 1]


def test_first_nonfinite_names_the_episode_and_field(rng):
    from uges_cli.data.transitions import first_nonfinite

    eps = [make_episode(rng, 3), make_episode(rng, 2), make_episode(rng, 2)]
    assert first_nonfinite(flatten(eps)) is None
    eps[2].observations[0, 1] = np.nan
    eps[1].rewards[1] = np.inf
    assert first_nonfinite(flatten(eps)) == (1, "rewards")
    eps[1].observations[2, 0] = np.nan  # its last row (T+1-th observation) counts too
    assert first_nonfinite(flatten(eps), chunk=2) == (1, "observations")
