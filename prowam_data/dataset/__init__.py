"""A LeRobot dataset as prowam reads and writes it: metadata (``meta``), frames (``reader``), labels (``writer``).

``Dataset(root)`` reads the metadata once (``meta/info.json``, tasks, data files, ``meta/prowam.json``)
and opens LeRobot's dataset object only when asked; a command opens one and passes it along (the
labelers, the model's data code, the LeRobot plugin).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from prowam_data.dataset.meta import (
    DatasetError,
    DatasetMeta,
    is_dataset,
    read_meta,
    read_prowam_meta,
    repo_id_of,
    require_dataset,
)
from prowam_data.dataset.reader import EpisodeRows, iter_episodes, open_lerobot
from prowam_data.dataset.writer import feature_info, write_features

__all__ = [
    "Dataset",
    "DatasetError",
    "DatasetMeta",
    "EpisodeRows",
    "feature_info",
    "is_dataset",
    "iter_episodes",
    "open_lerobot",
    "read_meta",
    "read_prowam_meta",
    "repo_id_of",
    "require_dataset",
    "write_features",
]


class Dataset:
    """One LeRobot dataset: its metadata read once, LeRobot's dataset object opened on first use."""

    def __init__(self, root: Path | str) -> None:
        self.meta = read_meta(Path(root))
        self._lerobot: Any = None

    @property
    def root(self) -> Path:
        return self.meta.root

    def lerobot(self) -> Any:
        """LeRobot's ``LeRobotDataset`` of this dataset (opened once)."""
        if self._lerobot is None:
            self._lerobot = open_lerobot(self.meta)
        return self._lerobot

    def episodes(self, keys: list[str], batch_rows: int = 1 << 16) -> Iterator[EpisodeRows]:
        """Episodes in row order with the numeric columns ``keys`` (``reader.iter_episodes``)."""
        return iter_episodes(self.meta, keys, batch_rows)
