"""The one exporter: a synchronised episode -> a one-episode LeRobot v3.0 dataset.

Everything goes through LeRobot's own writer (``LeRobotDataset.create``,
``add_frame``, ``save_episode``, ``finalize``) with video features encoded as the
frames arrive (``streaming_encoding=True``: no PNG round trip).
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data.export.episode import Episode
from prowam_data.mapping import Mapping

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config per video otherwise


def episode_features(mapping: Mapping, episode: Episode, first: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """LeRobot feature spec ({"dtype", "shape", "names"}) for one episode's frames."""
    feats: dict[str, dict[str, Any]] = {}
    for key, values in episode.numeric.items():
        feats[key] = {"dtype": "float32", "shape": (values.shape[1],), "names": episode.names[key]}
    for f in mapping.features:
        if f.is_image:
            feats[f.key] = {
                "dtype": "video",
                "shape": tuple(first[f.key].shape),
                "names": ["height", "width", "channels"],
            }
    return feats


def write_episode_dataset(
    root: Path,
    repo_id: str,
    mapping: Mapping,
    episode: Episode,
    frames: Iterator[dict[str, np.ndarray]],
) -> dict[str, dict[str, Any]]:
    """Write ``episode`` as a one-episode dataset at ``root`` (which must not exist).

    Returns the feature spec written. The dataset is finalized before returning.
    """
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    first = next(frames)
    features = episode_features(mapping, episode, first)
    encoder = RGBEncoderConfig(vcodec=mapping.video.vcodec, crf=mapping.video.crf, g=mapping.video.g)
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=mapping.fps,
        features=features,
        root=root,
        robot_type=mapping.robot_type or None,
        use_videos=True,
        rgb_encoder=encoder,
        streaming_encoding=True,
    )
    try:
        for frame in itertools.chain([first], frames):
            ds.add_frame({**frame, "task": episode.task})
        ds.save_episode(parallel_encoding=False)
    except BaseException:
        with contextlib.suppress(Exception):  # the caller removes root; keep the first error
            ds.clear_episode_buffer()
            ds.finalize()
        raise
    ds.finalize()
    return features
