"""Evaluations on a dense task (no ``is_success``, no ``--success-return``): success is not defined, not 0%."""

import json
from pathlib import Path
from types import SimpleNamespace

from uges_cli.cli.support import err
from uges_cli.cli.views import TrainProgress, print_evaluated, print_trained
from uges_cli.rollout.core import SuccessRule
from uges_cli.rollout.evaluation import evaluate, success_rate_of, success_text
from uges_cli.storage.atomic import to_json

DENSE = ("HalfCheetah-v5", {"max_episode_steps": 5})


def _zeros(obs):
    import numpy as np

    return np.zeros((len(obs), 6), dtype=np.float32)


def test_a_dense_evaluation_has_no_success_rate():
    res = evaluate(_zeros, *DENSE, 2, seed=0)
    assert res.success_rate is None and res.successes == [None, None]
    assert json.loads(to_json(res.to_dict()))["success_rate"] is None  # null in eval/*.json and metrics.jsonl
    # A threshold defines it.
    defined = evaluate(_zeros, *DENSE, 2, seed=0, success_rule=SuccessRule(min_return=-1e9))
    assert defined.success_rate == 1.0 and defined.successes == [True, True]


def test_the_rate_counts_undefined_episodes_as_failures_only_next_to_defined_ones():
    assert success_rate_of([None, None]) is None
    assert success_rate_of([True, None, False, True]) == 0.5
    assert success_rate_of([True, True]) == 1.0
    assert success_text(None) == "n/a" and success_text(0.25) == "25%" and success_text(0.25, 1) == "25.0%"


def test_the_tables_and_bars_say_n_a(tmp_path):
    ev = {"kind": "eval", "step": 5, "return_mean": -1.5, "success_rate": None, "normalized_score": None}
    trained = SimpleNamespace(path=Path(tmp_path / "t"), first_eval=ev, final_eval={**ev, "step": 10},
                              steps_per_s=3.0)
    result = SimpleNamespace(return_mean=-1.5, return_std=0.1, success_rate=None, length_mean=5.0,
                             normalized_score=None)
    with err.capture() as cap:
        print_trained(trained)
        print_evaluated([SimpleNamespace(train_name="t", step=10, result=result, video=None)], 2)
    out = cap.get()
    assert out.count("n/a") == 3 and "0%" not in out
    bar = TrainProgress("train", 10)
    try:
        bar(ev)
        assert bar.last["eval"] == "eval return -1.50 success n/a"
    finally:
        bar.stop()
