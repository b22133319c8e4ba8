"""The dataset layer: metadata read once per command, episodes streamed, clear errors on bad datasets."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from prowam_data.dataset import Dataset, DatasetError, read_meta
from prowam_data.dataset import meta as meta_module

REPO = Path(__file__).resolve().parents[3]


def test_metadata_of_the_sample(sample_dataset: Path) -> None:
    ds = Dataset(sample_dataset)
    info = json.loads((sample_dataset / "meta" / "info.json").read_text())
    assert ds.root == sample_dataset and ds.meta.fps == info["fps"] == 15
    assert ds.meta.total_frames == info["total_frames"] and ds.meta.features.keys() == info["features"].keys()
    assert ds.meta.repo_id == ds.meta.prowam["repo_id"]
    assert "ingest" in ds.meta.prowam and len(ds.meta.task_names) >= 1
    assert ds.meta.names("observation.state")[0] == "panda_joint1"


def test_episodes_cover_every_frame_in_order(sample_dataset: Path) -> None:
    ds = Dataset(sample_dataset)
    eps = list(ds.episodes(["observation.state"]))
    assert [e.episode_index for e in eps] == sorted(e.episode_index for e in eps)
    assert eps[0].start == 0 and all(a.stop == b.start for a, b in zip(eps, eps[1:], strict=False))
    assert eps[-1].stop == ds.meta.total_frames
    assert all(e.columns["observation.state"].shape == (e.frames, 9) for e in eps)
    assert np.isfinite(eps[0].columns["observation.state"]).all()


def test_lerobot_dataset_opens_once(sample_dataset: Path) -> None:
    ds = Dataset(sample_dataset)
    first = ds.lerobot()
    assert ds.lerobot() is first and first.meta.total_frames == ds.meta.total_frames


def test_label_gates_reads_prowam_meta_once(
    dataset_copy: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from prowam_data.labels import label_gates, load_label_config

    calls: list[Path] = []
    real = meta_module.read_prowam_meta
    monkeypatch.setattr(meta_module, "read_prowam_meta", lambda root: calls.append(Path(root)) or real(root))
    label_gates(dataset_copy, load_label_config(REPO / "sample_data" / "labels.toml"), plots_dir=None)
    assert calls == [dataset_copy]


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=f"{tmp_path}: not a LeRobot dataset"):
        Dataset(tmp_path)


def test_unreadable_prowam_meta(sample_dataset: Path, tmp_path: Path) -> None:
    root = tmp_path / "ds"
    shutil.copytree(sample_dataset / "meta", root / "meta")
    (root / "meta" / "prowam.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="prowam.json: unreadable prowam metadata"):
        read_meta(root)


def test_missing_data_files(sample_dataset: Path, tmp_path: Path) -> None:
    root = tmp_path / "ds"
    shutil.copytree(sample_dataset / "meta", root / "meta")
    with pytest.raises(DatasetError, match="no data/\\*/\\*.parquet for"):
        read_meta(root)
