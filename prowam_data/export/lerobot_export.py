"""The one exporter: a synchronised episode -> a one-episode LeRobot v3.0 dataset.

Everything goes through LeRobot's own writer (``LeRobotDataset.create``,
``add_frame``, ``save_episode``, ``finalize``) with video features encoded as the
frames arrive (``streaming_encoding=True``: no PNG round trip).

LeRobot's streaming encoder is built for live recording: when its per-camera queue
stays full for 0.1 s (the encoder is slower than the camera) it drops the frame and
logs a warning, and the video ends up shorter than the parquet data. A log is not a
camera: here a full queue makes the reader wait instead (:func:`_wait_when_full`),
which also bounds memory to ``ENCODER_QUEUE_FRAMES`` images per camera, and every
video's frame count is checked against the episode's after ``finalize()``.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import queue
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data.export.episode import Episode, EpisodeError
from prowam_data.mapping import Mapping

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config per video otherwise

ENCODER_QUEUE_FRAMES = 30  # images buffered per camera ahead of the encoder (LeRobot's default)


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


def _wait_when_full(encoder: Any) -> None:
    """Make a LeRobot ``StreamingVideoEncoder`` block on a full queue instead of dropping the frame."""
    for name in ("_frame_queues", "_threads", "_result_queues"):
        if not hasattr(encoder, name):  # pragma: no cover - guards a LeRobot upgrade
            raise RuntimeError(f"LeRobot's StreamingVideoEncoder has no {name}; check _wait_when_full")

    def feed_frame(self: Any, video_key: str, image: np.ndarray) -> None:
        frame = image.copy()  # as LeRobot's own feed_frame: callers may reuse the buffer
        while True:
            thread = self._threads[video_key]
            if not thread.is_alive():
                with contextlib.suppress(queue.Empty):
                    status, msg = self._result_queues[video_key].get_nowait()
                    if status == "error":
                        raise RuntimeError(f"encoder thread for {video_key} crashed: {msg}")
                raise RuntimeError(f"encoder thread for {video_key} is not alive")
            try:
                self._frame_queues[video_key].put(frame, timeout=1.0)
                return
            except queue.Full:
                continue  # the encoder is behind: wait for it (a reader can), never drop

    encoder.feed_frame = types.MethodType(feed_frame, encoder)


def _check_video_lengths(root: Path, features: dict[str, dict[str, Any]], frames: int) -> None:
    import av

    for key, feat in features.items():
        if feat["dtype"] != "video":
            continue
        for path in sorted((root / "videos" / key).rglob("*.mp4")):
            with av.open(str(path)) as container:
                n = container.streams.video[0].frames or sum(1 for p in container.demux(video=0) if p.size)
            if n != frames:
                raise EpisodeError(f"video {key}: the encoder wrote {n} of {frames} frames ({path.name})")


def preload_lerobot() -> None:
    """Import what ``write_episode_dataset`` imports (LeRobot's dataset package: seconds), ahead of the
    first episode."""
    from lerobot.configs.video import RGBEncoderConfig  # noqa: F401
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401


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
        encoder_queue_maxsize=ENCODER_QUEUE_FRAMES,
    )
    if ds.writer._streaming_encoder is not None:
        _wait_when_full(ds.writer._streaming_encoder)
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
    _check_video_lengths(root, features, episode.num_frames)
    return features
