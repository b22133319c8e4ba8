"""A LeRobot dataset's metadata, read once: ``meta/info.json``, the tasks, the data files and
prowam's own record (``meta/prowam.json``: ingest provenance, label parameters, the repo id)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data.constants import DEFAULT_REPO_PREFIX, PROWAM_META_FILE


class DatasetError(ValueError):
    """A dataset prowam cannot use (not LeRobot, unreadable metadata, a missing feature, ...);
    the message names the dataset and the problem."""


@dataclass
class DatasetMeta:
    """What commands need of a dataset before reading any frame (``meta/`` only)."""

    root: Path
    repo_id: str
    fps: int
    features: dict[str, dict[str, Any]]
    total_frames: int
    task_names: dict[int, str]  # task_index -> text
    data_files: list[Path]  # in the order LeRobot's modify_features walks them (sorted)
    prowam: dict[str, Any] = field(default_factory=dict)  # meta/prowam.json ({} if prowam did not write it)

    def names(self, key: str) -> list[str]:
        names = self.features[key].get("names")
        if isinstance(names, dict):  # LeRobot also allows {"axes": [...]}
            names = next(iter(names.values()), None)
        shape = self.features[key]["shape"]
        return list(names) if names else [f"{key}_{i}" for i in range(int(np.prod(shape)))]


def is_dataset(root: Path) -> bool:
    return (Path(root) / "meta" / "info.json").is_file()


def require_dataset(root: Path) -> None:
    if not is_dataset(root):
        raise DatasetError(f"{root}: not a LeRobot dataset (no meta/info.json)")


def read_prowam_meta(root: Path) -> dict[str, Any]:
    """prowam's metadata of a dataset, or {} for a dataset prowam did not write."""
    path = Path(root) / PROWAM_META_FILE
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: unreadable prowam metadata ({err})") from err


def repo_id_of(root: Path, prowam: dict[str, Any] | None = None) -> str:
    """The repo id prowam recorded for a dataset, else ``local/<folder name>``."""
    prowam = read_prowam_meta(root) if prowam is None else prowam
    return prowam.get("repo_id") or f"{DEFAULT_REPO_PREFIX}/{Path(root).name}"


def read_meta(root: Path) -> DatasetMeta:
    """meta/info.json, the task names, the data files and meta/prowam.json; no frame is read."""
    import pandas as pd  # lazy: pandas takes a second to import, not needed to refuse a bad path

    root = Path(root)
    require_dataset(root)
    prowam = read_prowam_meta(root)
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
        tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
        task_names = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
        features, fps, total = dict(info["features"]), int(info["fps"]), int(info["total_frames"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DatasetError(f"{root}: cannot open as a LeRobot dataset ({type(err).__name__}: {err})") from err
    files = sorted((root / "data").glob("*/*.parquet"))
    if total and not files:
        raise DatasetError(f"{root}: cannot open as a LeRobot dataset (no data/*/*.parquet for {total} frames)")
    return DatasetMeta(root, repo_id_of(root, prowam), fps, features, total, task_names, files, prowam)
