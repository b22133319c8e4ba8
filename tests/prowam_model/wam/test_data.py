"""Stage-2 rows: normalisers, the frame sampler and the collated batch (chunks and futures past the end)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from wam_helpers import TINY_W

from prowam_model.progress.model import load_progress_run
from prowam_model.wam.data import FrameSampler, Normalizer, collate, prepare


def test_normalizer_round_trip_and_floor() -> None:
    n = Normalizer.from_stats({"mean": [1.0, -2.0], "std": [2.0, 0.0]})
    x = np.array([[3.0, -2.0], [1.0, 5.0]], dtype=np.float32)
    np.testing.assert_allclose(n.inverse(n(x)), x, atol=1e-4)
    assert n.std[1] == pytest.approx(1e-6)  # a constant feature is not divided by zero
    assert Normalizer.from_dict(n.to_dict()).to_dict() == n.to_dict()


def test_collate_pads_past_the_episode_end(stage1: tuple[Path, Path]) -> None:
    root, progress_run = stage1
    config, progress, _ = load_progress_run(progress_run)
    data, text = prepare(root, config, progress)
    ep = data.episodes[0]
    t = ep.length - 2  # only 2 actions and no future frame at stride 2 left
    b = collate([ep], [(0, t), (0, 0)], TINY_W, text, progress, 100.0)
    h, nf = TINY_W.action_horizon, TINY_W.future_frames
    assert b.actions.shape == (2, h, ep.action.shape[1]) and b.future_images.shape[:2] == (2, nf)
    assert b.action_valid[0].tolist() == [True, True] + [False] * (h - 2) and b.action_valid[1].all()
    assert not b.future_valid[0].any() and b.future_valid[1].all()
    torch.testing.assert_close(b.actions[0, 2:], ep.action[-1].expand(h - 2, -1))  # padded with the last action
    torch.testing.assert_close(b.z[0], ep.z[t])


def test_frame_sampler_is_a_function_of_seed_and_step(stage1: tuple[Path, Path]) -> None:
    root, progress_run = stage1
    config, progress, _ = load_progress_run(progress_run)
    data, _ = prepare(root, config, progress)
    s = FrameSampler(data.episodes, 8, seed=1)
    assert s.at(5) == FrameSampler(data.episodes, 8, seed=1).at(5) and s.at(5) != s.at(6)
    assert all(0 <= t < data.episodes[e].length for e, t in s.at(0))
