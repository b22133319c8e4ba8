"""Reading episodes' numeric columns from a LeRobot dataset and writing label features back.

Labels are written with LeRobot's own ``dataset_tools.modify_features`` into a
temporary directory next to the dataset, which then replaces it in one step
(``fsutil.replace_dir``): an interrupted run leaves the old dataset intact. Running
again replaces the labels of the same names; every other column and every video
file is carried over unchanged.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data.constants import PROWAM_META_FILE
from prowam_data.fsutil import replace_dir
from prowam_data.meta import read_prowam_meta, repo_id_of, write_json_atomic

logger = logging.getLogger(__name__)


class DatasetError(ValueError):
    """A dataset that cannot be labeled (not LeRobot, missing a feature, ...)."""


@dataclass
class EpisodeTable:
    """The frames of a dataset in index order, split into episodes."""

    root: Path
    repo_id: str
    fps: int
    features: dict[str, dict[str, Any]]
    columns: dict[str, np.ndarray]  # key -> (N, ...) in global index order
    episode_index: np.ndarray  # int64 (N,)
    bounds: list[tuple[int, int, int]]  # (episode_index, start, stop) in row order
    tasks: dict[int, str]  # episode -> its first frame's task text

    def episode(self, key: str, k: int) -> np.ndarray:
        _, start, stop = self.bounds[k]
        return self.columns[key][start:stop]

    def names(self, key: str) -> list[str]:
        names = self.features[key].get("names")
        if isinstance(names, dict):  # LeRobot also allows {"axes": [...]}
            names = next(iter(names.values()), None)
        shape = self.features[key]["shape"]
        return list(names) if names else [f"{key}_{i}" for i in range(int(np.prod(shape)))]


def require_dataset(root: Path) -> None:
    if not (Path(root) / "meta" / "info.json").is_file():
        raise DatasetError(f"{root}: not a LeRobot dataset (no meta/info.json)")


def open_dataset(root: Path):  # noqa: ANN201 - LeRobotDataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    require_dataset(root)
    try:
        return LeRobotDataset(repo_id_of(root), root=root, video_backend="pyav")
    except Exception as err:  # LeRobot raises many types on a broken dataset
        raise DatasetError(f"{root}: cannot open as a LeRobot dataset ({type(err).__name__}: {err})") from err


def read_table(root: Path, keys: list[str]) -> EpisodeTable:
    """Numeric columns ``keys`` (those present) of every frame, with episode bounds and tasks."""
    ds = open_dataset(root)
    features = dict(ds.meta.features)
    present = [k for k in keys if k in features]
    hf = ds.hf_dataset.with_format(None)
    ep = np.asarray(hf["episode_index"], dtype=np.int64)
    order = np.argsort(np.asarray(hf["index"], dtype=np.int64), kind="stable")
    ep = ep[order]
    columns = {k: np.asarray(hf[k], dtype=np.float64)[order] for k in present}
    task_index = np.asarray(hf["task_index"], dtype=np.int64)[order]
    task_names = {int(i): str(t) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"], strict=True)}
    bounds: list[tuple[int, int, int]] = []
    start = 0
    for i in range(1, len(ep) + 1):
        if i == len(ep) or ep[i] != ep[start]:
            bounds.append((int(ep[start]), start, i))
            start = i
    tasks = {e: task_names[int(task_index[s])] for e, s, _ in bounds}
    return EpisodeTable(root, ds.repo_id, int(ds.meta.fps), features, columns, ep, bounds, tasks)


def write_features(
    root: Path,
    features: dict[str, tuple[np.ndarray, dict[str, Any]]],
    meta_key: str,
    provenance: dict[str, Any],
) -> None:
    """Add (or replace) ``features`` (values in global index order) and record provenance.

    ``provenance`` is stored under ``meta_key`` in ``meta/prowam.json``.
    """
    from lerobot.datasets.dataset_tools import modify_features

    root = Path(root)
    work = root.parent / f".{root.name}.prowam-labels"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        ds = open_dataset(root)
        old = [k for k in features if k in ds.meta.features]
        if old:  # LeRobot adds only new names: drop the old labels first
            stripped = work / "stripped"
            ds = modify_features(ds, remove_features=old, output_dir=stripped, repo_id=ds.repo_id)
        labeled = work / "labeled"
        modify_features(ds, add_features=features, output_dir=labeled, repo_id=ds.repo_id)
        meta = read_prowam_meta(root)
        meta.setdefault("repo_id", ds.repo_id)
        meta[meta_key] = provenance
        write_json_atomic(labeled / PROWAM_META_FILE, meta)
        for extra in sorted((root / "meta").glob("prowam*")):  # e.g. label plots kept in meta/
            if extra.name != Path(PROWAM_META_FILE).name and not (labeled / "meta" / extra.name).exists():
                (shutil.copytree if extra.is_dir() else shutil.copy2)(extra, labeled / "meta" / extra.name)
        replace_dir(labeled, root, work / "previous")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    logger.info("wrote %s to %s", ", ".join(features), root)


def feature_info(dim: int, names: list[str] | None = None) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [dim], "names": names}


def info_json(root: Path) -> dict[str, Any]:
    return json.loads((root / "meta" / "info.json").read_text())
