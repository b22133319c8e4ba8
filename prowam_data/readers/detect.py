"""Recognise logs by their content, and find them under directories."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import BinaryIO

from prowam_data.readers.errors import ReaderError

log = logging.getLogger(__name__)

ROS1_MAGIC = b"#ROSBAG V2.0"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
HDF5_USERBLOCKS = (512, 1024, 2048, 4096, 8192)  # where the signature sits after a user block
LOG_SUFFIXES = (".bag", ".mcap", ".hdf5", ".h5")


def is_rosbag2_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def detect_format(path: Path | str) -> str:
    """Return "ros1", "ros2" (a rosbag2 directory), "mcap" or "hdf5", judged by content."""
    path = Path(path)
    if path.is_dir():
        if is_rosbag2_dir(path):
            return "ros2"
        raise ReaderError(f"{path}: directory has no metadata.yaml, so it is not a rosbag2 bag")
    try:
        with path.open("rb") as f:
            head = f.read(len(SQLITE_MAGIC))
            hdf5 = head.startswith(HDF5_MAGIC) or _hdf5_after_userblock(f)
    except FileNotFoundError as err:
        raise ReaderError(f"{path}: no such file or directory") from err
    except OSError as err:
        raise ReaderError(f"{path}: cannot read ({err.strerror})") from err
    if not head:
        raise ReaderError(f"{path}: empty file")
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if hdf5:
        return "hdf5"
    if head.startswith(SQLITE_MAGIC):
        raise ReaderError(
            f"{path}: bare SQLite .db3 file; pass its rosbag2 bag directory (the one with metadata.yaml) instead"
        )
    raise ReaderError(f"{path}: not a ROS1 bag, ROS2 bag directory or MCAP file (nor an HDF5 file)")


def _episode_file(path: Path) -> bool:
    from prowam_data.readers.hdf5_reader import known_layout  # (that module imports this one)

    return bool(known_layout(path))


def _hdf5_after_userblock(f: BinaryIO) -> bool:
    for offset in HDF5_USERBLOCKS:
        f.seek(offset)
        if f.read(len(HDF5_MAGIC)) == HDF5_MAGIC:
            return True
    return False


def find_logs(paths: Sequence[Path]) -> list[Path]:
    """Expand paths into logs: logs are kept, other directories are searched recursively.

    A search lists rosbag2 directories and *.bag / *.mcap / *.hdf5 / *.h5 files whose content is a log
    (HDF5: in the ACT or robomimic layout; other HDF5 files, e.g. weights, are skipped),
    in sorted order, and never descends into a rosbag2 directory.
    """
    found: list[Path] = []
    for path in map(Path, paths):
        if not path.exists():
            raise ReaderError(f"{path}: no such file or directory")
        if path.is_dir() and not is_rosbag2_dir(path):
            found += _search(path)
        else:
            detect_format(path)
            found.append(path)
    return list(dict.fromkeys(found))


def _search(directory: Path) -> list[Path]:
    found: list[Path] = []
    for child in sorted(directory.iterdir()):
        if is_rosbag2_dir(child):
            found.append(child)
        elif child.is_dir():
            found += _search(child)
        elif child.suffix in LOG_SUFFIXES:
            try:
                fmt = detect_format(child)
            except ReaderError as err:
                log.warning("skipping %s", err)
                continue
            if fmt == "hdf5" and not _episode_file(child):
                log.warning("skipping %s: HDF5 file in neither the ACT nor the robomimic layout", child)
                continue
            found.append(child)
    return found
