"""A labeled LeRobot dataset's episodes as tensors (both stages read them), and the held-out split.

``load_episodes`` decodes every episode's frames once per process (training, evaluation and
the probes reuse them) at the model's input size, with the normalised a_{t-1}, the prefix
targets and r_t of ``prowam label-prefix``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from prowam_data.constants import ACTION, OBS_IMAGES_PREFIX, PREFIX_MASK, PREFIX_TARGET, PROGRESS_TIME
from prowam_data.dataset import Dataset

_FRAMES: dict[tuple[object, ...], torch.Tensor] = {}  # decoded, resized frames by (video, mtime, span, size)


class DataError(ValueError):
    """A dataset that lacks what training needs (the message says what is missing)."""


@dataclass
class EpisodeData:
    episode_index: int
    task: str
    images: torch.Tensor  # uint8 (T, 3, H, W), resized to the model's input
    prev_action: torch.Tensor  # float32 (T, A) normalised a_{t-1}; row 0 is unused (start token)
    prefix_target: torch.Tensor  # float32 (T, M_max)
    prefix_mask: torch.Tensor  # bool (M_max,) of this episode's task
    progress_time: torch.Tensor  # float32 (T,) r_t
    valid: torch.Tensor  # bool (T,)

    @property
    def length(self) -> int:
        return self.images.shape[0]


def _column(table: object, key: str) -> np.ndarray:
    values = np.asarray(table[key], dtype=np.float32)  # type: ignore[index]
    return values.reshape(len(values), -1)


def load_episodes(root: Path | Dataset, image_key: str | None, image_size: tuple[int, int]) -> list[EpisodeData]:
    """Every episode of ``root`` (a dataset folder, or a ``Dataset`` already open) with its frames decoded
    once (one pass per video)."""
    from lerobot.datasets.video_utils import decode_video_frames  # lazy: LeRobot's datasets import in seconds

    dataset = root if isinstance(root, Dataset) else Dataset(root)
    root = dataset.root
    ds = dataset.lerobot()
    features = ds.meta.features
    missing = [k for k in (PREFIX_TARGET, PREFIX_MASK, PROGRESS_TIME, ACTION) if k not in features]
    if missing:
        hint = " (run `prowam label-prefix` first)" if PREFIX_TARGET in missing else ""
        raise DataError(f"{root}: no {', '.join(missing)} feature{hint}")
    cams = [k for k in ds.meta.video_keys if k.startswith(OBS_IMAGES_PREFIX)]
    if image_key is None:
        if not cams:
            raise DataError(f"{root}: no camera feature ({OBS_IMAGES_PREFIX}<cam>) to train on")
        image_key = cams[0]
    elif image_key not in cams:
        raise DataError(f"{root}: no video feature {image_key!r} (cameras: {', '.join(cams) or 'none'})")
    table = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(table["episode_index"])
    stats = ds.meta.stats[ACTION]
    a_mean = np.asarray(stats["mean"], dtype=np.float32)
    a_std = np.maximum(np.asarray(stats["std"], dtype=np.float32), 1e-6)
    actions = (_column(table, ACTION) - a_mean) / a_std
    target = _column(table, PREFIX_TARGET)
    mask = _column(table, PREFIX_MASK) > 0.5
    r = _column(table, PROGRESS_TIME)[:, 0]
    tasks = {int(i): str(t) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"], strict=True)}
    task_col = np.asarray(table["task_index"])
    episodes = []
    for row in ds.meta.episodes:
        ep = int(row["episode_index"])
        rows = np.flatnonzero(ep_col == ep)
        start = float(row[f"videos/{image_key}/from_timestamp"])
        stamps = [start + k / ds.meta.fps for k in range(len(rows))]
        video = root / ds.meta.get_video_file_path(ep, image_key)
        key = (str(video.resolve()), video.stat().st_mtime_ns, start, len(rows), tuple(image_size))
        if key not in _FRAMES:  # decoded once per process (training runs, eval, probes reuse them)
            frames = decode_video_frames(video, stamps, ds.tolerance_s, backend="pyav", return_uint8=True)
            if tuple(frames.shape[-2:]) != tuple(image_size):  # (T, 3, h, w) -> (T, 3, H, W)
                frames = F.interpolate(
                    frames.float(), size=image_size, mode="bilinear", antialias=True, align_corners=False
                )
                frames = frames.round().clamp(0, 255).to(torch.uint8)
            _FRAMES[key] = frames.contiguous()
        frames = _FRAMES[key]
        prev = np.zeros_like(actions[rows])
        prev[1:] = actions[rows][:-1]  # a_{t-1}
        episodes.append(
            EpisodeData(
                episode_index=ep,
                task=tasks[int(task_col[rows[0]])],
                images=frames,
                prev_action=torch.from_numpy(prev),
                prefix_target=torch.from_numpy(target[rows]),
                prefix_mask=torch.from_numpy(mask[rows[0]]),
                progress_time=torch.from_numpy(r[rows]),
                valid=torch.ones(len(rows), dtype=torch.bool),
            )
        )
    return episodes


def split_episodes(
    indices: list[int], val_fraction: float, seed: int, val_episodes: Sequence[int] = (), dataset: Path | None = None
) -> tuple[list[int], list[int]]:
    """A deterministic held-out split (at least one episode on each side when possible).

    ``val_episodes`` names the held-out episodes explicitly (cross-validation folds);
    otherwise ``val_fraction`` of them are drawn with ``seed``.
    """
    if val_episodes:
        missing = sorted(set(val_episodes) - set(indices))
        if missing:
            raise DataError(f"{dataset}: val_episodes {missing} not in the dataset (episodes {sorted(indices)})")
        if not set(indices) - set(val_episodes):
            raise DataError(f"{dataset}: val_episodes {sorted(val_episodes)} leave no episode to train on")
        return sorted(set(indices) - set(val_episodes)), sorted(val_episodes)
    order = np.random.default_rng(seed).permutation(sorted(indices)).tolist()
    n_val = min(max(1, round(val_fraction * len(order))), len(order) - 1) if len(order) > 1 else 0
    return sorted(order[n_val:]), sorted(order[:n_val])


def write_split(path: Path, train: list[int], val: list[int], seed: int) -> None:
    path.write_text(json.dumps({"train": train, "val": val, "seed": seed}, indent=2) + "\n")
