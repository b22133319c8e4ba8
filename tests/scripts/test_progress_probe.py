"""scripts/progress_probe.py: ground-truth stages of the sample, folds, and the probe itself."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from prowam_model.episodes import EpisodeData

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def probe() -> ModuleType:
    spec = importlib.util.spec_from_file_location("progress_probe", REPO / "scripts" / "progress_probe.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stage_labels_follow_the_generator_timeline(probe: ModuleType, sample_dataset: Path) -> None:
    stages = probe.stage_labels(sample_dataset)
    gt = json.loads((REPO / "sample_data" / "ground_truth.json").read_text())["episodes"]
    meta = json.loads((sample_dataset / "meta" / "prowam.json").read_text())["ingest"]["episodes"]
    table = pq.read_table(sorted((sample_dataset / "data").rglob("*.parquet")), columns=["episode_index", "action"])
    episode_col = table.column("episode_index").to_numpy()
    gripper_cmd = np.stack(table.column("action").to_numpy(zero_copy_only=False))[:, -1]  # commanded width (m)
    assert sorted(stages) == list(range(len(meta))) and len(meta) <= len(gt)
    for k, labels in stages.items():
        assert len(labels) == meta[k]["frames"]
        assert np.all(np.diff(labels) >= 0) and set(labels.tolist()) == {0, 1, 2, 3, 4}  # in order, all five
        # approach ends when the gripper is commanded closed: the dataset's own action column (last
        # dimension, 0.08 m open, 0 closed) closes at the first grasp frame, give or take one frame
        first_closed = int(np.argmax(gripper_cmd[episode_col == k] < 0.04))
        assert abs(first_closed - int(np.argmax(labels == 1))) <= 1


def test_folds_hold_out_every_episode_once(probe: ModuleType) -> None:
    folds = probe.folds_of([3, 0, 1, 2, 4, 5, 6], 3)
    assert folds == [[0, 1, 2], [3, 4], [5, 6]]
    assert sorted(sum(probe.folds_of(list(range(10)), 5), [])) == list(range(10))


def test_probe_reads_a_linear_code_and_not_noise(probe: ModuleType) -> None:
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(4), 50)  # 4 training "episodes"
    y = np.tile(np.repeat(np.arange(5), 10), 4)  # 5 ordered stages per episode
    x = np.stack([y + 0.1 * rng.standard_normal(len(y)), rng.standard_normal(len(y))], 1)
    y_test = np.repeat(np.arange(5), 10)
    x_test = np.stack([y_test + 0.1 * rng.standard_normal(50), rng.standard_normal(50)], 1)
    fixed, by_cv = probe.probe_accuracy(x, y, groups, x_test, y_test)
    assert min(fixed, by_cv) >= 45  # stage is a linear function of feature 0 (C = 1 blurs the boundaries a little)
    fixed, by_cv = probe.probe_accuracy(x[:, 1:], y, groups, x_test[:, 1:], y_test)
    assert max(fixed, by_cv) < 25  # feature 1 is noise: near chance (10 of 50)


def test_hold_last_action_freezes_only_the_gripper_column(probe: ModuleType) -> None:
    prev = torch.arange(20, dtype=torch.float32).view(5, 4)  # (T, A), row 0 = the start row
    ep = EpisodeData(
        episode_index=0,
        task="t",
        images=torch.zeros(5, 3, 8, 8, dtype=torch.uint8),
        prev_action=prev,
        prefix_target=torch.zeros(5, 3),
        prefix_mask=torch.ones(3, dtype=torch.bool),
        progress_time=torch.linspace(0, 1, 5),
        valid=torch.ones(5, dtype=torch.bool),
    )
    held = probe.hold_last_action(ep).prev_action
    assert torch.equal(held[:, :3], prev[:, :3]) and torch.equal(held[:, 3], torch.full((5,), 7.0))
    assert torch.equal(ep.prev_action, prev)  # the episode itself is unchanged


def test_input_features_latch_the_gripper_and_read_only_the_past(probe: ModuleType) -> None:
    # (T, A) normalised a_{t-1}: joint 0 moves, the gripper (last dim) opens, closes at t = 3, reopens at t = 5
    prev = np.array([[0.0, 0.0], [1, 1], [2, 1], [4, -1], [7, -1], [7, 1], [7, 1]])
    f = probe.input_features(prev, mean_length=4.0)
    assert f.shape == (7, 3 * 2 + 3)
    a, t, closed_before, reopened, step1, step3 = f[:, :2], f[:, 2], f[:, 3], f[:, 4], f[:, 5:7], f[:, 7:9]
    assert np.array_equal(a[0], prev[1]) and np.array_equal(a[1:], prev[1:])  # start row replaced by row 1
    assert np.allclose(t, np.arange(7) / 4.0)
    assert closed_before.tolist() == [0, 0, 0, 1, 1, 1, 1] and reopened.tolist() == [0, 0, 0, 0, 0, 1, 1]
    assert step1[:, 0].tolist() == [0, 0, 1, 2, 3, 0, 0] and step3[:, 0].tolist() == [0, 0, 0, 3, 6, 5, 3]
    future_changed = prev.copy()
    future_changed[4:] = [[-5.0, 1], [9, -1], [0, -1]]
    assert np.array_equal(probe.input_features(future_changed, 4.0)[:4], f[:4])  # causal: rows <= t only
