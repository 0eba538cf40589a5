"""``uges run --fuse``: cells trained as one batched ensemble leave exactly the files of cells trained alone.

The smoke recipe with three samplers (UGES probes before each step, naive and
soa-only do not) and two seeds on two mixes: 12 cells, trained each alone
(``--fuse 1``), as one group in the driver (``--jobs 1``) and as two groups in two
workers (``--jobs 2``); then a fused run killed in the middle of its group and run
again. Every dataset, checkpoint tensor, metrics line, decision, evaluation and
report file must be the same bit for bit (``tests/run_compare.py``; timings aside).
"""

from __future__ import annotations

import random
from pathlib import Path

from run_compare import differences
from test_kill_resume import SMOKE, _temps, killed, uges

SETS = ["--set", 'train.samplers=["naive", "uges", "soa-only"]', "--set", "train.seeds=[0, 1]",
        "--set", "train.steps=90", "--set", "train.checkpoint_every=30", "--set", "train.eval_every=45",
        "--set", "report.n_boot=20"]


def _run(run: Path, *extra: str) -> None:
    uges("run", str(SMOKE), *SETS, "--run-dir", str(run), *extra)


def test_fused_cells_match_cells_trained_alone_and_resume_exactly(tmp_path):
    alone = tmp_path / "alone"
    _run(alone, "--fuse", "1", "--jobs", "1")
    one_group = tmp_path / "one-group"
    _run(one_group, "--fuse", "12", "--jobs", "1")
    two_groups = tmp_path / "two-groups"
    _run(two_groups, "--fuse", "12", "--jobs", "2")
    assert len(list((alone / "train").iterdir())) == 12
    assert differences(alone, one_group, drop_rates=True) == []
    assert differences(alone, two_groups, drop_rates=True) == []

    killed_run = tmp_path / "killed"
    ckpts = killed_run / "train"
    landed = killed(["run", str(SMOKE), *SETS, "--run-dir", str(killed_run), "--fuse", "12", "--jobs", "1"],
                    lambda: ckpts.exists() and any(ckpts.rglob("0000030.pt")), random.Random(30), max_delay=0.5)
    assert landed, "the run finished before the kill: the test did not test a resume"
    _run(killed_run, "--fuse", "12", "--jobs", "1")
    assert _temps(killed_run) == []
    assert differences(alone, killed_run, drop_rates=True) == []


def test_fused_image_cells_match_image_cells_trained_alone(tmp_path):
    """The same on depth images: each cell's CNNs run by themselves, heads, losses and Adam steps fused."""
    images = ["--set", 'env.options={obs = "depth", image_size = 48}', "--set", 'train.samplers=["naive", "uges"]',
              "--set", "train.seeds=[0, 1]", "--set", "train.steps=40", "--set", "train.checkpoint_every=20",
              "--set", "train.eval_every=20", "--set", "report.n_boot=20", "--set", "mix.expert_trajectories=[1]"]
    alone, fused = tmp_path / "alone", tmp_path / "fused"
    uges("run", str(SMOKE), *images, "--run-dir", str(alone), "--fuse", "1", "--jobs", "1")
    uges("run", str(SMOKE), *images, "--run-dir", str(fused), "--fuse", "4", "--jobs", "1")
    assert len(list((alone / "train").iterdir())) == 4
    assert differences(alone, fused, drop_rates=True) == []
