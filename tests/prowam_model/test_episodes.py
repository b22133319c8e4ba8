"""A labeled dataset's episodes as tensors, and the deterministic held-out split."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from prowam_cli.main import main
from prowam_data.dataset import Dataset
from prowam_model.episodes import DataError, load_episodes, split_episodes


def test_split_is_deterministic_and_never_empty() -> None:
    a = split_episodes(list(range(10)), 0.2, seed=3)
    assert a == split_episodes(list(range(10)), 0.2, seed=3) and len(a[1]) == 2
    assert sorted(a[0] + a[1]) == list(range(10)) and not set(a[0]) & set(a[1])
    assert split_episodes(list(range(10)), 0.2, seed=4) != a
    assert split_episodes([0, 1], 0.9, seed=0)[0]  # at least one episode left to train on
    assert split_episodes([0, 1, 2], 0.5, seed=0, val_episodes=[2]) == ([0, 1], [2])


@pytest.mark.parametrize(
    "val,match", [([7], r"val_episodes \[7\] not in the dataset"), ([0, 1, 2], "leave no episode to train on")]
)
def test_explicit_held_out_episodes_are_checked(val: list[int], match: str) -> None:
    with pytest.raises(DataError, match=match):
        split_episodes([0, 1, 2], 0.2, seed=0, val_episodes=val)


def test_episodes_of_a_labeled_dataset(sample_dataset: Path, tmp_path: Path) -> None:
    root = tmp_path / "ds"
    shutil.copytree(sample_dataset, root)
    with pytest.raises(DataError, match="run `prowam label-prefix` first"):
        load_episodes(root, None, (32, 32))
    assert main(["label-prefix", str(root)]) == 0
    ds = Dataset(root)
    eps = load_episodes(ds, None, (32, 32))
    lengths = [e.frames for e in ds.episodes([])]
    assert [e.length for e in eps] == lengths
    e = eps[0]
    assert e.images.dtype == torch.uint8 and e.images.shape == (e.length, 3, 32, 32)
    assert torch.equal(e.prev_action[0], torch.zeros_like(e.prev_action[0]))  # the start token: no a_{-1}
    assert e.progress_time[0] == 0.0 and float(e.progress_time[-1]) == pytest.approx(1.0)
    assert e.prefix_mask.sum() == e.prefix_target.shape[1] or e.prefix_mask.any()
    with pytest.raises(DataError, match="no video feature 'observation.images.side'"):
        load_episodes(root, "observation.images.side", (32, 32))
