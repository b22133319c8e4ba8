"""label-gates and label-prefix with ``--workers 2`` write what the serial run writes; the reader streams."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
from lerobot_helpers import load
from sample_episodes import N_TEST_EPISODES

from prowam_cli.main import main
from prowam_data.dataset import iter_episodes, read_meta

REPO = Path(__file__).resolve().parents[3]
LABELS = REPO / "sample_data" / "labels.toml"


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def label(dataset: Path, plots: Path, *workers: str) -> None:
    assert main(["label-gates", str(dataset), "--config", str(LABELS), "--plots", str(plots), *workers]) == 0
    assert main(["label-prefix", str(dataset), *workers]) == 0


def test_workers_2_equal_serial(sample_dataset: Path, tmp_path: Path) -> None:
    serial, parallel = tmp_path / "serial" / "dataset", tmp_path / "parallel" / "dataset"
    shutil.copytree(sample_dataset, serial)
    shutil.copytree(sample_dataset, parallel)
    label(serial, tmp_path / "serial" / "plots")
    label(parallel, tmp_path / "parallel" / "plots", "--workers", "2")
    digest = tree_digest(serial)
    assert any(k.startswith("data/") for k in digest)
    assert tree_digest(parallel) == digest  # every parquet file, video and meta file, byte for byte
    plots = tree_digest(tmp_path / "serial" / "plots")
    assert len(plots) == N_TEST_EPISODES  # one timeline per episode
    assert tree_digest(tmp_path / "parallel" / "plots") == plots


def test_iter_episodes_streams_in_small_batches(sample_dataset: Path) -> None:
    """Batches that cut episodes anywhere give the episodes and values LeRobot reads."""
    info = read_meta(sample_dataset)
    keys = ["observation.state", "observation.gripper", "not.a.feature"]
    whole = list(iter_episodes(info, keys))
    small = list(iter_episodes(info, keys, batch_rows=7))
    assert [(e.episode_index, e.start, e.frames, e.task) for e in small] == [
        (e.episode_index, e.start, e.frames, e.task) for e in whole
    ]
    table = load(sample_dataset).hf_dataset.with_format(None)
    state = np.asarray(table["observation.state"], dtype=np.float64)
    gripper = np.asarray(table["observation.gripper"], dtype=np.float64)
    episode = np.asarray(table["episode_index"])
    assert len(whole) == N_TEST_EPISODES and sum(e.frames for e in whole) == len(state)
    for e in small:
        assert set(e.columns) == {"observation.state", "observation.gripper"}
        np.testing.assert_array_equal(e.columns["observation.state"], state[e.start : e.stop])
        np.testing.assert_array_equal(e.columns["observation.gripper"], gripper[e.start : e.stop])
        assert (episode[e.start : e.stop] == e.episode_index).all()
