"""The failures-removed control: uniform over D_SOA's successful episodes and all of D_H."""

import json

import numpy as np
import pytest

from uges_cli.errors import UsageError
from uges_cli.sampling import make_sampler, successful_soa

# 12 episodes of 10 transitions: 0-9 are D_SOA, 10-11 D_H (120 transitions in all)
EPISODE_OF = np.arange(120) // 10
SOA = np.arange(100)
EXPERT = np.arange(100, 120)
# D_SOA episodes 0, 3, 4 and 8 succeeded; 5 records no success (counted as failed); D_H's are failures too
SUCCESS = [True, False, False, True, True, None, False, False, True, False, False, False]
KEPT_EPISODES = {0, 3, 4, 8}


def _make(seed=0, batch=64):
    return make_sampler("failures-removed", SOA, EXPERT, batch, seed, episode_of=EPISODE_OF, episode_success=SUCCESS)


def test_never_draws_a_failed_soa_episode_and_draws_all_of_d_h():
    s = _make()
    idx = np.concatenate([s.next_batch() for _ in range(300)])
    soa_drawn = set(EPISODE_OF[idx[idx < 100]].tolist())
    assert soa_drawn == KEPT_EPISODES
    assert set(idx[idx >= 100].tolist()) == set(EXPERT.tolist())  # D_H kept whole, failed or not
    # uniform over what is left: 40 D_SOA and 20 D_H transitions
    assert s.expert_share == pytest.approx(20 / 60, abs=0.02)
    assert s.name == "failures-removed"


def test_successful_soa_keeps_the_transitions_of_successful_episodes():
    kept = successful_soa(SOA, EPISODE_OF, SUCCESS)
    np.testing.assert_array_equal(kept, np.concatenate([np.arange(e * 10, e * 10 + 10) for e in sorted(KEPT_EPISODES)]))


def test_a_dataset_without_success_labels_is_one_line_error():
    with pytest.raises(UsageError, match="needs each episode's success") as e:
        _make_with([None] * 12)
    assert "\n" not in str(e.value)
    with pytest.raises(UsageError, match="none of the 10 D_SOA episodes succeeded"):
        _make_with([False] * 10 + [True, True])
    with pytest.raises(UsageError, match="needs the dataset's episodes"):
        make_sampler("failures-removed", SOA, EXPERT, 8, 0)
    with pytest.raises(UsageError, match="needs D_H"):
        make_sampler("failures-removed", SOA, EXPERT[:0], 8, 0, episode_of=EPISODE_OF, episode_success=SUCCESS)


def _make_with(success):
    return make_sampler("failures-removed", SOA, EXPERT, 8, 0, episode_of=EPISODE_OF, episode_success=success)


def test_failures_removed_resumes_to_the_same_batches():
    whole, first = _make(seed=2, batch=8), _make(seed=2, batch=8)
    a = [whole.next_batch() for _ in range(30)]
    b = [first.next_batch() for _ in range(12)]
    second = _make(seed=5, batch=8)
    second.load_state_dict(json.loads(json.dumps(first.state_dict())))
    b += [second.next_batch() for _ in range(18)]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
