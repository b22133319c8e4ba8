from __future__ import annotations

from pathlib import Path

import pytest

from prowam_data.readers import ReaderError, detect_format, find_logs


@pytest.fixture
def logs(tmp_path: Path, samples, writers) -> dict[str, Path]:
    return {
        "ros1": writers["ros1"](tmp_path / "ep1.bag", samples),
        "ros2": writers["ros2"](tmp_path / "ep2", samples),
        "mcap": writers["mcap_ros2"](tmp_path / "ep3.mcap", samples),
    }


def test_detects_each_format_by_content(logs: dict[str, Path], tmp_path: Path) -> None:
    for fmt, path in logs.items():
        assert detect_format(path) == fmt
    renamed = tmp_path / "episode.data"
    renamed.write_bytes(logs["ros1"].read_bytes())
    assert detect_format(renamed) == "ros1"
    assert detect_format(str(logs["mcap"])) == "mcap"


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "empty file"),
        (
            b"\x00\x13garbage bytes that are no log" * 3,
            "not a ROS1 bag, ROS2 bag directory or MCAP",
        ),
        (b"SQLite format 3\x00" + bytes(100), "bare SQLite .db3.*metadata.yaml"),
    ],
)
def test_rejects_non_logs(tmp_path: Path, content: bytes, match: str) -> None:
    path = tmp_path / "x.bag"
    path.write_bytes(content)
    with pytest.raises(ReaderError, match=match) as info:
        detect_format(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_rejects_plain_directory_and_missing_path(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match="no metadata.yaml"):
        detect_format(tmp_path)
    with pytest.raises(ReaderError, match="no such file"):
        detect_format(tmp_path / "nope.bag")


def test_find_logs_searches_recursively_and_keeps_bag_dirs_whole(tmp_path: Path, samples, writers) -> None:
    root = tmp_path / "data"
    (root / "b" / "deeper").mkdir(parents=True)
    mcap = writers["mcap_ros2"](root / "b" / "deeper" / "z.mcap", samples)
    bag = writers["ros1"](root / "a.bag", samples)
    ros2 = writers["ros2"](root / "b" / "ep", samples, storage="mcap")  # holds a .mcap inside
    (root / "junk.bag").write_bytes(b"not a bag at all")
    (root / "notes.txt").write_text("hello")
    assert find_logs([root]) == [bag, mcap, ros2]
    assert find_logs([ros2, bag]) == [ros2, bag]


def test_find_logs_rejects_missing_and_non_log_paths(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match="no such file"):
        find_logs([tmp_path / "missing"])
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(ReaderError, match="not a ROS1 bag"):
        find_logs([tmp_path / "x.txt"])
