"""CQLSACGroup: CQL-SAC cells trained as one stacked ensemble give each cell exactly what it gets alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uges_cli.algos.cql_sac import CQLSACConfig, CQLSACLearner
from uges_cli.algos.cql_sac_group import CQLSACGroup, fusable, fuse_key

OBS, B = 5, 16
#: Action bounds by action size: A = 1 puts B * A = 16 values in a tensor, less than one unrolled SIMD block.
BOUNDS = {2: ([-1.0, -2.0], [1.0, 0.5]), 1: ([-2.0], [2.0])}


def _learner(seed: int, a: int = 2, **kw) -> CQLSACLearner:
    cfg = CQLSACConfig(**{"n_critics": 3, "hidden_sizes": (16, 16), "n_action_samples": 2, "seed": seed, **kw})
    return CQLSACLearner(OBS, *BOUNDS[a], cfg)


def _batch(rng: np.random.Generator, a: int = 2) -> dict[str, torch.Tensor]:
    low, high = BOUNDS[a]
    return {"obs": torch.as_tensor(rng.normal(size=(B, OBS)), dtype=torch.float32),
            "actions": torch.as_tensor(rng.uniform(low, high, size=(B, a)), dtype=torch.float32),
            "rewards": torch.as_tensor(rng.random(B), dtype=torch.float32),
            "next_obs": torch.as_tensor(rng.normal(size=(B, OBS)), dtype=torch.float32),
            "terminated": torch.as_tensor(rng.random(B) < 0.2, dtype=torch.float32)}


def _tensors(learner: CQLSACLearner) -> dict[str, torch.Tensor]:
    state = learner.state_dict()
    out = {}
    for net in ("actor", "critic", "target"):
        out.update({f"{net}.{k}": v for k, v in state[net].items()})
    out["log_temp"], out["log_alpha"] = state["log_temp"], state["log_alpha"]
    for opt in ("actor_opt", "critic_opt", "temp_opt", "alpha_opt"):
        for i, s in state[opt]["state"].items():
            out.update({f"{opt}.{i}.{k}": v for k, v in s.items() if torch.is_tensor(v)})
    return out


# Cells that differ in everything a cell may have of its own: seed, learning rates, CQL weight and threshold,
# a fixed or tuned alpha and temperature, discount, Polyak rate, an actor warm start that ends mid-run
# (step 3 of 6) or lasts the whole run.
CELLS = [dict(), dict(critic_lr=1e-3, actor_lr=3e-4), dict(conservative_weight=1.0, alpha_threshold=2.0),
         dict(alpha_lr=0.0, temp_lr=0.0, initial_alpha=0.5), dict(gamma=0.9, tau=0.05),
         dict(initial_temperature=0.3, alpha_lr=1e-3), dict(bc_steps=3), dict(bc_steps=100, actor_lr=1e-3)]
# Group-wide forms of the losses.
FORMS = {"default": dict(), "soft-member-mean": dict(soft_q_backup=True, target_reduction="member",
                                                     actor_reduction="mean"),
         "bf16": dict(precision="bf16"), "sac": dict(conservative_weight=0.0)}


def _train(group_of: list[int], steps: int, form: dict, redo_every: int = 0, a: int = 2) -> dict[int, tuple]:
    """Train the cells ``group_of`` together; each cell's batches and draws depend only on the cell.

    With ``redo_every``, every so many steps a cell's first pass is on another batch than it trains on
    (as when UGES turns its candidate down), so the group splices in a pass of its own.
    """
    learners = [_learner(10 + c, a, **{**CELLS[c], **form}) for c in group_of]
    gens = [torch.Generator().manual_seed(1000 + c) for c in group_of]
    group = CQLSACGroup(learners, B, gens)
    rngs = {c: np.random.default_rng(100 + c) for c in group_of}
    logs: dict[int, list] = {c: [] for c in group_of}
    cells = list(range(len(group_of)))
    for step in range(steps):
        cands = [_batch(rngs[c], a) for c in group_of]
        batches, kept = [], []
        for c, cand in zip(group_of, cands):
            redo = redo_every and (step + c) % redo_every == 0
            batches.append(_batch(rngs[c], a) if redo else cand)
            kept.append(not redo)
        q = group.first_pass(cells, cands)
        u = group.uncertainty(q, cands)
        metrics = group.update(cells, batches, q, kept)
        for c, m, uu in zip(group_of, metrics, u):
            logs[c].append((m, uu))
    return {c: (lr, logs[c]) for c, lr in zip(group_of, learners)}


@pytest.mark.parametrize("form, a", [(form, 2) for form in FORMS] + [("default", 1), ("soft-member-mean", 1)])
@pytest.mark.parametrize("redo_every", [0, 3])
def test_a_cell_trained_in_a_group_is_bit_for_bit_the_cell_trained_alone(form, a, redo_every, one_thread):
    together = _train(list(range(len(CELLS))), steps=6, form=FORMS[form], redo_every=redo_every, a=a)
    for c in range(len(CELLS)):
        alone = _train([c], steps=6, form=FORMS[form], redo_every=redo_every, a=a)[c]
        ta, tg = _tensors(alone[0]), _tensors(together[c][0])
        assert ta.keys() == tg.keys()
        for k in ta:
            assert torch.equal(ta[k], tg[k]), f"cell {c}: {k}"
        assert alone[1] == together[c][1], f"cell {c}: metrics or uncertainty differ"
        assert alone[0].num_updates == together[c][0].num_updates == 6


def test_the_group_computes_what_the_learner_computes(one_thread):
    # A group of one and CQLSACLearner.update are the same losses: close (not bitwise: other memory layouts).
    rng = np.random.default_rng(0)
    batch = _batch(rng)
    for form in FORMS.values():
        ref, mine = _learner(3, **form), _learner(3, **form)
        torch.manual_seed(7)
        expected = ref.update(batch)
        group = CQLSACGroup([mine], B, [torch.Generator().manual_seed(7)])
        got = group.update([0], [batch])[0]
        assert got.keys() == expected.keys()
        for k in expected:
            assert got[k] == pytest.approx(expected[k], rel=1e-4, abs=1e-5), (form, k)
        for (k, a), b in zip(ref.critic.state_dict().items(), mine.critic.state_dict().values()):
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), (form, k)
        for (k, a), b in zip(ref.actor.state_dict().items(), mine.actor.state_dict().values()):
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), (form, k)


def test_only_cells_of_one_shape_fuse():
    a, b = _learner(0), _learner(1, soft_q_backup=True)
    assert fusable(a, B) and fuse_key(a, B) != fuse_key(b, B)
    with pytest.raises(ValueError, match="share one fuse_key"):
        CQLSACGroup([a, b], B, [torch.Generator(), torch.Generator()])
    assert fuse_key(a, B) != fuse_key(_learner(0, n_action_samples=3), B)
    # The paper's scale takes the per-member loop and the chunked kernel on CPU: it trains alone.
    full = CQLSACLearner(OBS, *BOUNDS[2], CQLSACConfig(n_critics=2, hidden_sizes=(256, 256), n_action_samples=10))
    assert not fusable(full, 256)


def test_a_worker_trains_at_most_max_group_cql_sac_runs_in_one_group():
    from types import SimpleNamespace

    from uges_cli.algos.cql_sac_group import MAX_GROUP
    from uges_cli.commands.train_loop import partition

    runs = [SimpleNamespace(learner=_learner(s), cfg=SimpleNamespace(batch_size=B)) for s in range(MAX_GROUP + 2)]
    runs.insert(1, SimpleNamespace(learner=_learner(9, soft_q_backup=True), cfg=SimpleNamespace(batch_size=B)))
    groups = partition(runs)
    assert [len(g) for g in groups] == [MAX_GROUP, 2, 1]
    assert groups[2][0] is runs[1]  # another fuse key: a group of its own
