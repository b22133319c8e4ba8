"""Reading a LeRobot dataset: episodes' numeric columns streamed from the parquet files, or the whole
dataset through LeRobot (``LeRobotDataset``, for its video decoding)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from prowam_data.dataset.meta import DatasetError, DatasetMeta


@dataclass
class EpisodeRows:
    """One episode's frames: the requested numeric columns and where its rows sit.

    ``start`` counts rows over the data files in :attr:`DatasetMeta.data_files` order,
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


def open_lerobot(meta: DatasetMeta):  # noqa: ANN201 - LeRobotDataset
    """LeRobot's dataset object of ``meta.root`` (videos decoded with PyAV)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # lazy: LeRobot's datasets import in seconds

    try:
        return LeRobotDataset(meta.repo_id, root=meta.root, video_backend="pyav")
    except Exception as err:  # LeRobot raises many types on a broken dataset
        raise DatasetError(f"{meta.root}: cannot open as a LeRobot dataset ({type(err).__name__}: {err})") from err


def _numeric(column: Any) -> np.ndarray:
    """An arrow column of floats or of fixed-length float lists -> (N,) or (N, D) float64."""
    import pyarrow as pa

    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        n = len(column)
        flat = column.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return column.to_numpy(zero_copy_only=False).astype(np.float64)


def iter_episodes(meta: DatasetMeta, keys: list[str], batch_rows: int = 1 << 16) -> Iterator[EpisodeRows]:
    """Episodes in row order, reading only ``keys`` (those present) plus the index columns.

    Streams: one batch of at most ``batch_rows`` rows of one file is held at a time,
    plus the rows of the episode being collected (an episode may span batches and files).
    """
    import pyarrow.parquet as pq

    present = [k for k in keys if k in meta.features]
    wanted = [*present, "episode_index", "task_index"]
    pending: dict[str, list[np.ndarray]] = {}
    current: tuple[int, int, int] | None = None  # (episode, start row, task_index)
    seen: set[int] = set()
    row = 0

    def flush() -> EpisodeRows:
        assert current is not None
        ep, start, task_index = current
        if ep in seen:
            raise DatasetError(f"{meta.root}: episode {ep} is split over non-adjacent rows of the data files")
        seen.add(ep)
        cols = {k: np.concatenate(pending[k]) for k in present}
        task = meta.task_names.get(task_index)
        if task is None:
            raise DatasetError(f"{meta.root}: episode {ep} has task_index {task_index}, not in meta/tasks.parquet")
        return EpisodeRows(ep, start, task, cols, row - start)

    for path in meta.data_files:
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
    if row != meta.total_frames:
        raise DatasetError(f"{meta.root}: the data files hold {row} frames, meta/meta.json says {meta.total_frames}")
