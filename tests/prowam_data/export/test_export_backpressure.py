"""A video encoder slower than the reader: LeRobot's streaming encoder would drop frames; ours waits."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import av
import lerobot.datasets.video_utils as video_utils
import pytest

from prowam_cli.main import main
from prowam_data.export import lerobot_export

WriteEpisode = Callable[..., Path]  # the write_episode fixture of conftest.py


class SlowImage:
    """PIL's Image with a ``fromarray`` that takes 0.12 s: each frame stays in the queue past LeRobot's 0.1 s."""

    def __init__(self, image: object) -> None:
        self._image = image

    def fromarray(self, array: object) -> object:
        time.sleep(0.12)
        return self._image.fromarray(array)  # type: ignore[attr-defined]


def test_slow_encoder_loses_no_frame(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = write_episode("ep", "mcap", seconds=1.0)
    monkeypatch.setattr(video_utils, "Image", SlowImage(video_utils.Image))
    monkeypatch.setattr(lerobot_export, "ENCODER_QUEUE_FRAMES", 2)  # full after two frames
    out = tmp_path / "ds"
    assert main(["ingest", str(log), "--mapping", str(mapping_file), "--out", str(out), "--no-progress"]) == 0
    (video,) = out.glob("videos/**/*.mp4")
    with av.open(str(video)) as container:
        decoded = sum(1 for _ in container.decode(video=0))
    info = (out / "meta" / "info.json").read_text()
    assert f'"total_frames": {decoded},' in info and decoded >= 10
