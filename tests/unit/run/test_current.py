"""Is a dataset on disk current? Keys that do not change its bits never make it stale."""

from dataclasses import asdict

from uges_cli.config.collect import CollectConfig
from uges_cli.run.current import DATASET_IGNORES, changed, json_round_trip


def test_a_collection_recorded_before_hold_existed_is_still_current():
    # `hold` only says when the teleop window closed; runs recorded before it was an option lack the key.
    want = json_round_trip(asdict(CollectConfig(episodes=3)))
    recorded = {k: v for k, v in want.items() if k != "hold"}
    assert changed(recorded, want, DATASET_IGNORES) == []
    assert changed(recorded, {**want, "seed": 1}, DATASET_IGNORES) == ["seed"]  # a real change still counts
