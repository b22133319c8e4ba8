"""logwriter's compressed logs: what the writers' own compression options produce reads back
through the readers exactly like the uncompressed log (the sample's ROS1 and rosbag2 logs
are compressed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from synthetic_logs import TYPES, episode_messages

from prowam_data.readers import open_log
from prowam_data.readers.logwriter import COMPRESSIONS, write_log

CASES = [(fmt, c) for fmt, options in COMPRESSIONS.items() for c in options]


def _records(path: Path) -> list:
    with open_log(path) as reader:
        return list(reader.messages(list(TYPES)))


def _name(fmt: str) -> str:
    return "log.bag" if fmt == "ros1" else "bag"


@pytest.mark.parametrize(("fmt", "compression"), CASES)
def test_compressed_log_reads_like_uncompressed(tmp_path: Path, fmt: str, compression: str) -> None:
    msgs = episode_messages(1.0)
    plain = write_log(tmp_path / "plain" / _name(fmt), fmt, TYPES, msgs)
    packed = write_log(tmp_path / "packed" / _name(fmt), fmt, TYPES, msgs, compression=compression)
    expected = _records(plain)
    assert len(expected) == len(msgs)
    got = _records(packed)
    assert [type(r) for r in got] == [type(r) for r in expected]
    np.testing.assert_equal([tuple(r) for r in got], [tuple(r) for r in expected])  # NamedTuples with arrays
    # ... and it really is compressed, as the format records it
    if fmt == "ros1":  # every chunk header says how its chunk is compressed
        assert b"compression=none" in plain.read_bytes()
        assert f"compression={compression}".encode() in packed.read_bytes()
        assert b"compression=none" not in packed.read_bytes()
    else:
        info = yaml.safe_load((packed / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert (info["compression_mode"], info["compression_format"]) == (compression, "zstd")
        if compression == "file":
            assert all(p.endswith(".zstd") for p in info["relative_file_paths"])


@pytest.mark.parametrize(
    ("fmt", "compression", "match"),
    [
        ("ros1", "zstd", "compression 'zstd' is not available for 'ros1'"),
        ("mcap", "file", "compression 'file' is not available for 'mcap'"),
        ("ros2-sqlite3", "bz2", "compression 'bz2' is not available for 'ros2-sqlite3'"),
        ("ros3", None, "unknown log format 'ros3'"),
    ],
)
def test_bad_format_or_compression(tmp_path: Path, fmt: str, compression: str | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        write_log(tmp_path / "x", fmt, TYPES, episode_messages(0.2), compression=compression)
    assert not (tmp_path / "x").exists()
