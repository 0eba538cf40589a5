"""DiscreteCQLGroup: cells trained as one stacked ensemble give each cell exactly what it gets alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uges_cli.algos.cql import DiscreteCQLConfig, DiscreteCQLLearner
from uges_cli.algos.cql_group import DiscreteCQLGroup, fusable, fuse_key

OBS, A, B = 6, 3, 16


IMAGE = (1, 48, 48)  # the smallest image the CNN takes


def _learner(seed: int, image: str | None = None, **kw) -> DiscreteCQLLearner:
    """A state learner, or with ``image`` (a precision) one on uint8 images with a CNN per member."""
    if image is not None:
        cfg = DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(16,), seed=seed, precision=image, **kw)
        return DiscreteCQLLearner(IMAGE, A, cfg)
    cfg = DiscreteCQLConfig(n_critics=3, n_quantiles=8, hidden_sizes=(32, 32), seed=seed, **kw)
    return DiscreteCQLLearner((OBS,), A, cfg)


def _batch(rng: np.random.Generator, image: bool = False) -> dict[str, torch.Tensor]:
    def obs() -> torch.Tensor:
        if image:
            return torch.from_numpy(rng.integers(0, 256, (B, *IMAGE), dtype=np.uint8))
        return torch.as_tensor(rng.normal(size=(B, OBS)), dtype=torch.float32)

    return {"obs": obs(), "actions": torch.as_tensor(rng.integers(0, A, B)),
            "rewards": torch.as_tensor(rng.random(B), dtype=torch.float32), "next_obs": obs(),
            "terminated": torch.as_tensor(rng.random(B) < 0.2, dtype=torch.float32)}


def _tensors(learner: DiscreteCQLLearner) -> dict[str, torch.Tensor]:
    state = learner.state_dict()
    out = {f"critic.{k}": v for k, v in state["critic"].items()}
    out.update({f"target.{k}": v for k, v in state["target"].items()})
    for i, s in state["optimizer"]["state"].items():
        out.update({f"adam.{i}.{k}": v for k, v in s.items()})
    return out


# Cells that differ in everything a cell may have of its own: seed, lr, CQL weight, discount, target period, clipping.
CELLS = [dict(), dict(lr=3e-4), dict(alpha=0.5), dict(gamma=0.9, target_update_interval=3),
         dict(max_grad_norm=0.1), dict(lr=1e-3, alpha=8.0, target_update_interval=2)]


def _train(group_of: list[int], steps: int, redo_every: int = 0,
           image: str | None = None) -> dict[int, tuple[DiscreteCQLLearner, list]]:
    """Train the cells ``group_of`` together for ``steps`` steps; each cell's batches depend only on the cell.

    With ``redo_every``, every so many steps a cell's first pass is on other observations than its batch
    (as when UGES turns down its candidate), so the group splices in a pass of its own. With ``image``
    (a precision), the cells learn from images.
    """
    learners = [_learner(10 + c, image, **CELLS[c]) for c in group_of]
    group = DiscreteCQLGroup(learners, B)
    rngs = {c: np.random.default_rng(100 + c) for c in group_of}
    logs: dict[int, list] = {c: [] for c in group_of}
    pics = image is not None
    for step in range(steps):
        cands = [_batch(rngs[c], pics) for c in group_of]
        batches, kept = [], []
        for c, cand in zip(group_of, cands):
            redo = redo_every and (step + c) % redo_every == 0
            batches.append(_batch(rngs[c], pics) if redo else cand)
            kept.append(not redo)
        z = group.forward([b["obs"] for b in cands], list(range(len(group_of))))
        u = group.uncertainty(z, cands)
        metrics = group.update(list(range(len(group_of))), batches, z, kept)
        for c, m, uu in zip(group_of, metrics, u):
            logs[c].append((m, uu))
    return {c: (lr, logs[c]) for c, lr in zip(group_of, learners)}


@pytest.mark.parametrize("redo_every", [0, 3])
def test_a_cell_trained_in_a_group_is_bit_for_bit_the_cell_trained_alone(redo_every):
    torch.set_num_threads(1)
    together = _train(list(range(len(CELLS))), steps=7, redo_every=redo_every)
    for c in range(len(CELLS)):
        alone = _train([c], steps=7, redo_every=redo_every)[c]
        ta, tg = _tensors(alone[0]), _tensors(together[c][0])
        assert ta.keys() == tg.keys()
        for k in ta:
            assert torch.equal(ta[k], tg[k]), f"cell {c}: {k}"
        assert alone[1] == together[c][1], f"cell {c}: metrics or uncertainty differ"
        assert alone[0].num_updates == together[c][0].num_updates == 7


# fp32 takes the CNNs' per-member loop; auto, bf16 on CPUs that have it, the fused member_cnn node.
@pytest.mark.parametrize("precision", ["fp32", "auto"])
@pytest.mark.parametrize("redo_every", [0, 3])
def test_image_cells_in_a_group_are_bit_for_bit_the_cells_alone(precision, redo_every):
    torch.set_num_threads(1)
    cells = [0, 2, 3, 5]  # seeds, CQL weights, discounts, target periods and learning rates of their own
    together = _train(cells, steps=4, redo_every=redo_every, image=precision)
    for c in cells:
        alone = _train([c], steps=4, redo_every=redo_every, image=precision)[c]
        ta, tg = _tensors(alone[0]), _tensors(together[c][0])
        assert ta.keys() == tg.keys() and any(k.startswith("critic.encoder") for k in ta)
        for k in ta:
            assert torch.equal(ta[k], tg[k]), f"cell {c}: {k}"
        assert alone[1] == together[c][1], f"cell {c}: metrics or uncertainty differ"


@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_an_image_group_of_one_is_the_learners_own_update(precision):
    """``uges train`` trains a single image run as a group of one: the same numbers as the learner's update."""
    torch.set_num_threads(1)
    own, grouped = _learner(7, precision, alpha=1.0), _learner(7, precision, alpha=1.0)
    group = DiscreteCQLGroup([grouped], B)
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(4):
        m_own = own.update(_batch(r1, True))
        m_group = group.update([0], [_batch(r2, True)])[0]
        assert m_own == m_group
    for k, v in _tensors(own).items():
        assert torch.equal(v, _tensors(grouped)[k]), k


def test_cells_really_differ_and_learn_their_own_way():
    torch.set_num_threads(1)
    out = _train([0, 1, 2], steps=5)
    w = [out[c][0].critic.mlp.layers[0].weight for c in range(3)]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])
    # A cell's update moves only its own parameters: the same cell with another neighbour is unchanged.
    other = _train([0, 2], steps=5)
    assert torch.equal(other[0][0].critic.mlp.layers[0].weight, w[0])


def test_only_cells_of_one_shape_fuse():
    a, b = _learner(0), _learner(1, alpha=0.0)
    assert fusable(a, B) and fuse_key(a, B) != fuse_key(b, B)
    with pytest.raises(ValueError, match="share one fuse_key"):
        DiscreteCQLGroup([a, b], B)
    wide = DiscreteCQLLearner((OBS,), A, DiscreteCQLConfig(n_critics=3, n_quantiles=8, hidden_sizes=(64, 32)))
    assert fuse_key(a, B) != fuse_key(wide, B)
    image = DiscreteCQLLearner(IMAGE, A, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,)))
    assert fusable(image, B) and fuse_key(image, B) != fuse_key(a, B)
    fp32 = DiscreteCQLLearner(IMAGE, A, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,),
                                                          precision="fp32"))
    assert fusable(fp32, B) and (fuse_key(fp32, B) != fuse_key(image, B)) == (image.critic.encoder.compute_dtype
                                                                            is not None)
    shared = DiscreteCQLLearner(IMAGE, A, DiscreteCQLConfig(n_critics=2, n_quantiles=4, hidden_sizes=(8,),
                                                            image_encoder="shared"))
    assert not fusable(shared, B)  # one CNN for all members: trains alone
