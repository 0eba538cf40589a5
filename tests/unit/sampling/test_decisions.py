"""The decisions log: saved with checkpoints, resumed, read back for matched controls."""

import numpy as np
import pytest

from uges_cli.errors import UgesError
from uges_cli.sampling.decisions import (
    DecisionLog,
    matched_expert_batches,
    matched_share,
    read_decisions,
    run_length_text,
    run_lengths,
    timing_stats,
)


def _fill(log, steps, start=1):
    for t in range(start, start + steps):
        log.append(t, float(t % 4 == 0), t / 10, 0.5)


def test_save_resume_and_read_back(tmp_path):
    path = tmp_path / "decisions.npz"
    log = DecisionLog(path, "uges", "quantile")
    _fill(log, 8)
    log.save()
    _fill(log, 4, start=9)  # steps past the checkpoint, lost in an interruption
    resumed = DecisionLog(path, "uges", "quantile")
    resumed.resume_from(8)
    _fill(resumed, 12, start=9)
    resumed.save()
    d = read_decisions(tmp_path)  # a run folder works too
    np.testing.assert_array_equal(d.step, np.arange(1, 21))
    assert d.sampler == "uges" and d.rule == "quantile"
    assert d.expert_batches == 5 and d.share == pytest.approx(0.25)
    assert matched_share(path) == pytest.approx(0.25)
    assert matched_expert_batches(path, 20) == 5
    assert matched_expert_batches(path, 200) == 50  # another length: the same share
    with pytest.raises(UgesError, match="decisions up to step 30"):
        DecisionLog(path, "uges").resume_from(30)
    with pytest.raises(UgesError, match="missing"):
        DecisionLog(tmp_path / "none.npz", "uges").resume_from(3)


def test_run_lengths_and_timing():
    e = np.array([0, 0, 1, 1, 1, 0, 1, 0, 0, 0], bool)
    ex, so = run_lengths(e)
    assert ex.tolist() == [3, 1] and so.tolist() == [2, 1, 3]
    assert run_length_text(e) == "S2 E3 S1 E1 S3"
    alt = timing_stats(np.arange(100) % 2 == 0)
    assert alt.switch_rate == 1.0 and alt.switch_ratio == pytest.approx(2.0)
    block = timing_stats(np.arange(100) < 50)
    assert block.longest_expert_run == 50 and block.switch_ratio < 0.05
