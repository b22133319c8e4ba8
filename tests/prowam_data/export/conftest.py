"""Fixtures writing small synthetic logs with the real writers (see tests/helpers/synthetic_logs.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from synthetic_logs import MAPPING, TYPES, episode_messages

from prowam_data.readers.logwriter import write_log

WriteEpisode = Callable[..., Path]


@pytest.fixture
def write_episode(tmp_path: Path) -> WriteEpisode:
    """write_episode(name, fmt="ros1", **knobs) -> path of a new log under tmp_path/logs."""

    def write(name: str, fmt: str = "ros1", **knobs: object) -> Path:
        suffix = {"ros1": ".bag", "mcap": ".mcap"}.get(fmt, "")
        msgs = episode_messages(**knobs)  # type: ignore[arg-type]
        topics = {m.topic for m in msgs}
        return write_log(
            tmp_path / "logs" / f"{name}{suffix}", fmt, {t: ty for t, ty in TYPES.items() if t in topics}, msgs
        )

    return write


@pytest.fixture
def mapping_file(tmp_path: Path) -> Path:
    p = tmp_path / "mapping.toml"
    p.write_text(MAPPING)
    return p
