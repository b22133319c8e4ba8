"""A tiny stage-2 run on the labeled sample's tiny stage-1 run (``stage1``, tests/conftest.py), shared by the
stage-2 tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from wam_helpers import TINY_W

from prowam_model.wam.train import WAMTrainConfig, train_wam

TINY_T = WAMTrainConfig(steps=60, batch_size=8, lr=3e-3, warmup_steps=0, checkpoint_every=30, log_every=1)


@pytest.fixture(scope="session")
def stage2(stage1: tuple[Path, Path]) -> Path:
    """A 60-step TINY_W stage-2 run (checkpoints at steps 30 and 60)."""
    root, progress = stage1
    run = root.parent / "wam"
    train_wam(root, run, progress, TINY_W, TINY_T)
    return run
