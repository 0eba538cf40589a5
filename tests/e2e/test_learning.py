"""Learning is tested by learning: a short offline run on Monolith `state` must get clearly better."""

from uges_cli.commands.collect import CollectConfig, collect
from uges_cli.commands.mix import MixConfig, mix
from uges_cli.commands.train import TrainConfig, train
from uges_cli.runs import RunDir


def test_short_cql_run_beats_its_start(tmp_path):
    run = RunDir(tmp_path)
    collect(CollectConfig(policy="random", episodes=60, seed=0), run)
    collect(CollectConfig(policy="scripted", episodes=20, seed=100), run)
    mix(MixConfig(soa="random", expert="scripted", ratio="2:1"), run)
    result = train(TrainConfig(dataset="mix", sampler="uges", steps=1000, seed=0, n_critics=2, n_quantiles=16,
                               hidden=[64, 64], batch_size=32, alpha=4.0, target_update_interval=100,
                               eval_every=0, eval_episodes=20, checkpoint_every=1000, log_every=100), run)
    start, end = result.first_eval["success_rate"], result.final_eval["success_rate"]
    # an untrained greedy policy almost never reaches the monolith; the scripted expert always does
    assert end >= start + 0.4, (start, end)
    assert end >= 0.7, (start, end)
