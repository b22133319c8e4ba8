"""``open_log``: the one entry point from a path to the reader of its format (detected by content)."""

from __future__ import annotations

from pathlib import Path

from prowam_data.readers.base import LogReader
from prowam_data.readers.detect import detect_format
from prowam_data.readers.hdf5_reader import Hdf5Reader
from prowam_data.readers.mcap_reader import McapLogReader
from prowam_data.readers.rosbags_reader import RosbagsReader


def open_log(path: Path | str, demo: str | None = None, rate_hz: float | None = None) -> LogReader:
    """Open a ROS1 bag, rosbag2 directory, MCAP file or HDF5 episode file, recognised by content.

    HDF5 only: ``demo`` picks a robomimic demo group (default: the first), ``rate_hz`` the
    recording rate of the rows (default: what the file records).
    """
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "hdf5":
        return Hdf5Reader(path, demo=demo, rate_hz=rate_hz)
    return McapLogReader(path) if fmt == "mcap" else RosbagsReader(path)
