"""Opening datasets in tests the way users do (imported as ``lerobot_helpers``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def load(root: Path):  # noqa: ANN201 - LeRobotDataset
    """``LeRobotDataset`` of a local dataset, decoding video with PyAV."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")


def column(table, key: str) -> np.ndarray:  # noqa: ANN001 - datasets.Dataset
    """A feature column as (N, D) (LeRobot stores one-value features as scalars)."""
    values = np.array(table[key], dtype=np.float64)
    return values.reshape(len(values), -1)
