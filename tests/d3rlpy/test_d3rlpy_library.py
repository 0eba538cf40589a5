"""The d3rlpy bridge against d3rlpy itself: its episodes are the dataset's, and it trains on them.

Run in a venv with d3rlpy (``pip install -e '.[d3rlpy]' pytest``; ``.ci/run`` makes one): d3rlpy 2.8
pins gymnasium 1.0.0, so it is not in the ``test`` extra, and this folder is not collected by the
main suite (``norecursedirs`` in pyproject.toml). Here a missing d3rlpy is an import error, never a skip.
"""

import d3rlpy
import numpy as np
from d3rlpy_fixtures import minari_episodes

from uges_cli.data.d3rlpy_bridge import to_d3rlpy


def test_d3rlpy_episodes_are_the_datasets_episodes(mix_run):
    path = mix_run / "datasets" / "mix-v0"
    ds = to_d3rlpy(path)
    eps = minari_episodes(path)
    assert len(ds.episodes) == len(eps)
    for k, (mine, ep) in enumerate(zip(ds.episodes, eps)):
        np.testing.assert_array_equal(mine.observations, ep.observations[:-1], err_msg=f"episode {k}")
        np.testing.assert_array_equal(mine.actions.reshape(-1), ep.actions, err_msg=f"episode {k}")
        np.testing.assert_array_equal(mine.rewards.reshape(-1), ep.rewards.astype(np.float32))
        assert mine.terminated == bool(ep.terminations[-1])


def test_get_minari_pairs_later_episodes_with_the_wrong_actions(mix_run, monkeypatch):
    """What README says of ``d3rlpy.datasets.get_minari``: T+1 observations against T actions."""
    from d3rlpy.datasets import get_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(mix_run / "datasets"))
    ds, env = get_minari("mix-v0")
    env.close()
    eps = minari_episodes(mix_run / "datasets" / "mix-v0")
    aligned = [np.array_equal(d.observations, e.observations[:-1]) for d, e in zip(ds.episodes, eps)]
    assert aligned == [True] + [False] * (len(eps) - 1)  # only the first: each episode shifts the next by a row


def test_d3rlpy_trains_on_a_uges_mix_through_the_bridge(mix_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever d3rlpy writes lands here
    algo = d3rlpy.algos.DiscreteCQLConfig(batch_size=8).create(device="cpu:0")
    out = algo.fit(to_d3rlpy(mix_run / "datasets" / "mix-v0"), n_steps=20, n_steps_per_epoch=20,
                   show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    (epoch, metrics), = out
    assert epoch == 1 and np.isfinite(metrics["loss"])
