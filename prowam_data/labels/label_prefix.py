"""``prowam label-prefix``: write progress time and prefix soft targets into a dataset.

Only the ``episode_index`` and ``task_index`` columns are read, file by file; the
targets of each episode are computed by ``workers`` processes and collected in
episode order (the same result for any number of workers).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data import __version__
from prowam_data.constants import PREFIX_MASK, PREFIX_TARGET, PROGRESS_TIME
from prowam_data.dataset import Dataset, feature_info, write_features
from prowam_data.fsutil import exclusive_lock
from prowam_data.labels.prefix import PrefixConfig, prefix_targets, progress_time
from prowam_data.labels.workers import map_ordered

META_KEY = "label_prefix"


@dataclass
class PrefixReport:
    episodes: int
    frames: int
    width: int  # the dataset's largest M
    tokens: dict[str, list[str]]  # task -> its tokens


_WIDTH_SIGMA: tuple[int, float] = (0, 1.0)  # this worker's (width, sigma)


def _init_worker(width: int, sigma: float) -> None:
    global _WIDTH_SIGMA
    _WIDTH_SIGMA = (width, sigma)


def _targets(frames_tokens: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(r (T,), y (T, width), mask (width,)) of one episode of T frames and an M-token task."""
    frames, m = frames_tokens
    width, sigma = _WIDTH_SIGMA
    y, mask = prefix_targets(frames, m, sigma, width)
    return progress_time(frames), y, mask


def label_prefix(
    root: Path,
    tokenize: Callable[[str], list[str]],
    tokenizer_info: dict[str, Any],
    cfg: PrefixConfig | None = None,
    workers: int = 1,
) -> PrefixReport:
    """Compute r_t, y_{t,j} and the prefix mask for every frame and write them into ``root``."""
    root = Path(root)
    cfg = cfg or PrefixConfig()
    with exclusive_lock(root):
        ds = Dataset(root)
        info = ds.meta
        bounds = [(e.start, e.stop, e.task) for e in ds.episodes([])]  # (start, stop, task) per episode
        tokens = {task: tokenize(task) for task in sorted({task for _, _, task in bounds})}
        empty = [t for t, tok in tokens.items() if not tok]
        if empty:
            raise ValueError(f"{root}: task {empty[0]!r} has no tokens")
        width = max(len(t) for t in tokens.values())
        n = info.total_frames
        r = np.zeros((n, 1), dtype=np.float32)
        y = np.zeros((n, width), dtype=np.float32)
        mask = np.zeros((n, width), dtype=np.float32)
        jobs = ((stop - start, len(tokens[task])) for start, stop, task in bounds)
        for (start, stop, _), (_, res) in zip(
            bounds, map_ordered(_targets, jobs, workers, _init_worker, (width, cfg.sigma)), strict=True
        ):
            r[start:stop, 0], y[start:stop], mask[start:stop] = res
        positions = [f"j{j}" for j in range(1, width + 1)]
        provenance = {
            "prowam_version": __version__,
            "tokenizer": tokenizer_info,
            "params": dataclasses.asdict(cfg),
            "width": width,
            "tasks": {task: {"tokens": tok, "num_tokens": len(tok)} for task, tok in tokens.items()},
        }
        write_features(
            info,
            {
                PROGRESS_TIME: (r, feature_info(1, ["r_t"])),
                PREFIX_TARGET: (y, feature_info(width, positions)),
                PREFIX_MASK: (mask, feature_info(width, positions)),
            },
            META_KEY,
            provenance,
        )
    return PrefixReport(len(bounds), n, width, tokens)
