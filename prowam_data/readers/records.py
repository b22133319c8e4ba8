"""Typed records yielded by every log reader.

Readers know nothing about LeRobot: they turn ROS1 bags, ROS2 bags and MCAP files
into these records, with integer-nanosecond stamps, and the exporter maps them to
frames. ``t_ns`` is the receive (log) time; ``header_t_ns`` is the message's own
``header.stamp`` where it has one, else ``None``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class TopicInfo(NamedTuple):
    """One topic of a log: what ``inspect`` and ``--scaffold`` show."""

    name: str
    msgtype: str  # normalised ROS2 style, e.g. "sensor_msgs/msg/JointState"
    count: int
    first_t_ns: int | None  # receive time of the first message; None when empty
    last_t_ns: int | None
    supported: bool  # prowam can turn its messages into records

    @property
    def duration_s(self) -> float:
        if self.first_t_ns is None or self.last_t_ns is None:
            return 0.0
        return (self.last_t_ns - self.first_t_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        """Mean message rate over the topic's own span (0 for fewer than 2 messages)."""
        if self.count < 2 or self.duration_s <= 0:
            return 0.0
        return (self.count - 1) / self.duration_s


class JointStateRecord(NamedTuple):
    """sensor_msgs/JointState."""

    topic: str
    t_ns: int
    header_t_ns: int | None
    name: tuple[str, ...]
    position: np.ndarray  # float64 (n,)
    velocity: np.ndarray  # float64 (n,) or (0,)
    effort: np.ndarray  # float64 (n,) or (0,)


class ImageRecord(NamedTuple):
    """sensor_msgs/CompressedImage or sensor_msgs/Image, still encoded.

    Decoding is left to ``prowam_data.readers.images.decode_image`` so that only
    the images picked for the frame grid are ever decoded.
    """

    topic: str
    t_ns: int
    header_t_ns: int | None
    # "jpeg", "png", "cv2jpeg" (compressed; see images.CV2_JPEG)
    # or a raw encoding: "rgb8", "bgr8", "rgba8", "bgra8", "mono8"
    encoding: str
    width: int  # 0 for compressed images (known only after decoding)
    height: int
    step: int  # row stride in bytes for raw images, 0 for compressed
    data: bytes


class StringRecord(NamedTuple):
    """std_msgs/String."""

    topic: str
    t_ns: int
    header_t_ns: int | None
    text: str


class ArrayRecord(NamedTuple):
    """std_msgs/Float64MultiArray, Float32MultiArray, Float64, Float32, Bool (1.0 / 0.0); HDF5 rows."""

    topic: str
    t_ns: int
    header_t_ns: int | None
    values: np.ndarray  # float64 (n,)


class PoseRecord(NamedTuple):
    """geometry_msgs/PoseStamped (or Pose): position xyz then quaternion xyzw."""

    topic: str
    t_ns: int
    header_t_ns: int | None
    frame_id: str
    values: np.ndarray  # float64 (7,): x, y, z, qx, qy, qz, qw


Record = JointStateRecord | ImageRecord | StringRecord | ArrayRecord | PoseRecord
