"""Log readers: ROS1 bags, ROS2 bag directories, MCAP files and HDF5 episode files to typed records."""

from __future__ import annotations

from prowam_data.readers.base import LogReader
from prowam_data.readers.convert import SUPPORTED_TYPES, normalize_type, to_record
from prowam_data.readers.detect import detect_format, find_logs
from prowam_data.readers.errors import ReaderError
from prowam_data.readers.hdf5_reader import Hdf5Reader
from prowam_data.readers.images import ImageDecodeError, decode_image, resize_image
from prowam_data.readers.mcap_reader import McapLogReader
from prowam_data.readers.open import open_log
from prowam_data.readers.records import (
    ArrayRecord,
    ImageRecord,
    JointStateRecord,
    PoseRecord,
    Record,
    StringRecord,
    TopicInfo,
)
from prowam_data.readers.rosbags_reader import RosbagsReader

__all__ = [
    "SUPPORTED_TYPES",
    "ArrayRecord",
    "Hdf5Reader",
    "ImageDecodeError",
    "ImageRecord",
    "JointStateRecord",
    "LogReader",
    "McapLogReader",
    "PoseRecord",
    "ReaderError",
    "Record",
    "RosbagsReader",
    "StringRecord",
    "TopicInfo",
    "decode_image",
    "detect_format",
    "find_logs",
    "normalize_type",
    "open_log",
    "resize_image",
    "to_record",
]
