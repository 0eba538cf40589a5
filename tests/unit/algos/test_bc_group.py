"""BCGroup: behaviour-cloning cells trained as one stack give each cell exactly what it gets alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uges_cli.algos.bc import BCConfig, BehaviourCloning
from uges_cli.algos.bc_group import BCGroup, fusable, fuse_key

OBS, B = 5, 16
pytestmark = pytest.mark.usefixtures("one_thread")


def _learner(seed: int, discrete: bool, a: int, lr: float = 1e-3) -> BehaviourCloning:
    cfg = BCConfig(hidden_sizes=(16, 16), lr=lr, seed=seed)
    if discrete:
        return BehaviourCloning(OBS, n_actions=a, config=cfg)
    return BehaviourCloning(OBS, low=[-2.0] * a, high=[1.0] * a, config=cfg)


def _batch(rng: np.random.Generator, discrete: bool, a: int) -> dict[str, torch.Tensor]:
    acts = rng.integers(0, a, B) if discrete else rng.uniform(-2.0, 1.0, size=(B, a)).astype(np.float32)
    return {"obs": torch.as_tensor(rng.normal(size=(B, OBS)), dtype=torch.float32), "actions": torch.as_tensor(acts)}


def _train(group_of: list[int], discrete: bool, a: int, steps: int = 6) -> dict[int, tuple]:
    learners = [_learner(10 + c, discrete, a, lr=1e-3 * (1 + c)) for c in group_of]
    group = BCGroup(learners, B)
    rngs = {c: np.random.default_rng(100 + c) for c in group_of}
    logs: dict[int, list] = {c: [] for c in group_of}
    cells = list(range(len(group_of)))
    for _ in range(steps):
        batches = [_batch(rngs[c], discrete, a) for c in group_of]
        out = group.first_pass(cells, batches)
        for c, m in zip(group_of, group.update(cells, batches, out, [True] * len(cells))):
            logs[c].append(m)
    return {c: (lr, logs[c]) for c, lr in zip(group_of, learners)}


# a = 1: B * a = 16 outputs, less than one unrolled SIMD block
@pytest.mark.parametrize("discrete, a", [(True, 3), (True, 2), (False, 2), (False, 1)])
def test_a_cell_trained_in_a_group_is_bit_for_bit_the_cell_trained_alone(discrete, a):
    together = _train(list(range(5)), discrete, a)
    for c in range(5):
        alone = _train([c], discrete, a)[c]
        sa, sg = alone[0].state_dict(), together[c][0].state_dict()
        for k in sa["policy"]:
            assert torch.equal(sa["policy"][k], sg["policy"][k]), (c, k)
        for i, st in sa["optimizer"]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, sg["optimizer"]["state"][i][k]), (c, i, k)
        assert alone[1] == together[c][1]
        assert alone[0].num_updates == together[c][0].num_updates == 6


@pytest.mark.parametrize("discrete", [True, False])
def test_the_group_computes_what_the_learner_computes(discrete):
    batch = _batch(np.random.default_rng(0), discrete, 2)
    ref, mine = _learner(3, discrete, 2), _learner(3, discrete, 2)
    expected = ref.update(batch)
    got = BCGroup([mine], B).update([0], [batch])[0]
    assert got.keys() == expected.keys()
    for k in expected:
        assert got[k] == pytest.approx(expected[k], rel=1e-5, abs=1e-7), k
    for (k, x), y in zip(ref.policy.state_dict().items(), mine.policy.state_dict().values()):
        assert torch.allclose(x, y, rtol=1e-5, atol=1e-7), k


def test_only_cells_of_one_shape_fuse():
    a, b = _learner(0, True, 3), _learner(1, False, 3)
    assert fusable(a, B) and fusable(b, B) and fuse_key(a, B) != fuse_key(b, B)
    assert fuse_key(a, B) != fuse_key(_learner(0, True, 4), B) and fuse_key(a, B) != fuse_key(a, 2 * B)
    with pytest.raises(ValueError, match="share one fuse_key"):
        BCGroup([a, b], B)
