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
from collections.abc import Iterator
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
class DatasetInfo:
    """What labeling needs of a dataset before reading any frame (meta/ only)."""

    root: Path
    repo_id: str
    fps: int
    features: dict[str, dict[str, Any]]
    total_frames: int
    task_names: dict[int, str]  # task_index -> text
    data_files: list[Path]  # in the order LeRobot's modify_features walks them (sorted)

    def names(self, key: str) -> list[str]:
        names = self.features[key].get("names")
        if isinstance(names, dict):  # LeRobot also allows {"axes": [...]}
            names = next(iter(names.values()), None)
        shape = self.features[key]["shape"]
        return list(names) if names else [f"{key}_{i}" for i in range(int(np.prod(shape)))]


@dataclass
class EpisodeRows:
    """One episode's frames: the requested numeric columns and where its rows sit.

    ``start`` counts rows over the data files in :attr:`DatasetInfo.data_files` order,
    the order in which ``write_features`` takes the label values.
    """

    episode_index: int
    start: int
    task: str
    columns: dict[str, np.ndarray]  # key -> (T,) for one-value features, else (T, D); float64
    frames: int

    @property
    def stop(self) -> int:
        return self.start + self.frames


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


def read_info(root: Path) -> DatasetInfo:
    """meta/info.json, the task names and the list of data files; no frame is read."""
    import pandas as pd

    root = Path(root)
    require_dataset(root)
    try:
        info = info_json(root)
        tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
        task_names = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
        features, fps, total = dict(info["features"]), int(info["fps"]), int(info["total_frames"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DatasetError(f"{root}: cannot open as a LeRobot dataset ({type(err).__name__}: {err})") from err
    files = sorted((root / "data").glob("*/*.parquet"))
    if total and not files:
        raise DatasetError(f"{root}: cannot open as a LeRobot dataset (no data/*/*.parquet for {total} frames)")
    return DatasetInfo(root, repo_id_of(root), fps, features, total, task_names, files)


def _numeric(column: Any) -> np.ndarray:
    """An arrow column of floats or of fixed-length float lists -> (N,) or (N, D) float64."""
    import pyarrow as pa

    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        n = len(column)
        flat = column.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return column.to_numpy(zero_copy_only=False).astype(np.float64)


def iter_episodes(info: DatasetInfo, keys: list[str], batch_rows: int = 1 << 16) -> Iterator[EpisodeRows]:
    """Episodes in row order, reading only ``keys`` (those present) plus the index columns.

    Streams: one batch of at most ``batch_rows`` rows of one file is held at a time,
    plus the rows of the episode being collected (an episode may span batches and files).
    """
    import pyarrow.parquet as pq

    present = [k for k in keys if k in info.features]
    wanted = [*present, "episode_index", "task_index"]
    pending: dict[str, list[np.ndarray]] = {}
    current: tuple[int, int, int] | None = None  # (episode, start row, task_index)
    seen: set[int] = set()
    row = 0

    def flush() -> EpisodeRows:
        assert current is not None
        ep, start, task_index = current
        if ep in seen:
            raise DatasetError(f"{info.root}: episode {ep} is split over non-adjacent rows of the data files")
        seen.add(ep)
        cols = {k: np.concatenate(pending[k]) for k in present}
        task = info.task_names.get(task_index)
        if task is None:
            raise DatasetError(f"{info.root}: episode {ep} has task_index {task_index}, not in meta/tasks.parquet")
        return EpisodeRows(ep, start, task, cols, row - start)

    for path in info.data_files:
        try:
            batches = pq.ParquetFile(path).iter_batches(batch_size=batch_rows, columns=wanted)
        except (OSError, ValueError) as err:
            raise DatasetError(f"{path}: unreadable data file ({type(err).__name__}: {err})") from err
        for batch in batches:
            ep_col = batch.column("episode_index").to_numpy(zero_copy_only=False).astype(np.int64)
            task_col = batch.column("task_index").to_numpy(zero_copy_only=False).astype(np.int64)
            values = {k: _numeric(batch.column(k)) for k in present}
            cuts = np.flatnonzero(np.diff(ep_col)) + 1
            for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(ep_col)], strict=True):
                if hi <= lo:
                    continue
                ep = int(ep_col[lo])
                if current is not None and current[0] != ep:
                    yield flush()
                    current = None
                if current is None:
                    current = (ep, row, int(task_col[lo]))
                    pending = {k: [] for k in present}
                for k in present:
                    pending[k].append(values[k][lo:hi])
                row += int(hi - lo)
    if current is not None:
        yield flush()
    if row != info.total_frames:
        raise DatasetError(f"{info.root}: the data files hold {row} frames, meta/info.json says {info.total_frames}")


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
