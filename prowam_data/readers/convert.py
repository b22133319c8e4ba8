"""Decoded message objects to records: the one place that knows message layouts.

Decoded messages come as rosbags dataclasses, mcap_ros2 / mcap_ros1 dynamic objects
(attribute access) or dicts (JSON in MCAP); ``get`` reads a field from any of them.
Converters are keyed by the normalised ROS2-style type name.
"""

from __future__ import annotations

import base64
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from prowam_data.readers.errors import ReaderError, brief
from prowam_data.readers.records import (
    ArrayRecord,
    ImageRecord,
    JointStateRecord,
    PoseRecord,
    Record,
    StringRecord,
)

RAW_IMAGE_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")


def normalize_type(name: str) -> str:
    """ROS1 "pkg/Type" -> "pkg/msg/Type"; ROS2 names are returned unchanged."""
    pkg, _, rest = name.partition("/")
    return f"{pkg}/msg/{rest}" if rest and "/" not in rest else name


def get(obj: Any, *names: str) -> Any:
    """The first of ``names`` present on ``obj``, as an attribute or a dict key."""
    for name in names:
        if isinstance(obj, Mapping):
            if name in obj:
                return obj[name]
        elif hasattr(obj, name):
            return getattr(obj, name)
    raise KeyError(f"no field {'/'.join(names)}")


def _floats(values: Any) -> np.ndarray:
    return np.array(values, dtype=np.float64).reshape(-1)


def _bytes(data: Any) -> bytes:
    if isinstance(data, str):  # JSON carries uint8[] as base64
        return base64.b64decode(data)
    if isinstance(data, np.ndarray):
        return data.astype(np.uint8, copy=False).tobytes()
    return bytes(data)


def _stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) or ROS1 time (secs, nsecs) -> int ns."""
    return int(get(stamp, "sec", "secs")) * 1_000_000_000 + int(get(stamp, "nanosec", "nsecs", "nsec"))


def _header_ns(msg: Any) -> int:
    return _stamp_ns(get(get(msg, "header"), "stamp"))


def _joint_state(msg: Any, topic: str, t_ns: int) -> JointStateRecord:
    return JointStateRecord(
        topic,
        t_ns,
        _header_ns(msg),
        tuple(str(n) for n in get(msg, "name")),
        _floats(get(msg, "position")),
        _floats(get(msg, "velocity")),
        _floats(get(msg, "effort")),
    )


def _compressed_image(msg: Any, topic: str, t_ns: int) -> ImageRecord:
    fmt = str(get(msg, "format")).lower()
    encoding = "png" if "png" in fmt else "jpeg" if "jpeg" in fmt or "jpg" in fmt else None
    if encoding is None or "compresseddepth" in fmt:
        raise ReaderError(f"{topic} at t_ns={t_ns}: unsupported CompressedImage format {fmt!r} (supported: jpeg, png)")
    return ImageRecord(topic, t_ns, _header_ns(msg), encoding, 0, 0, 0, _bytes(get(msg, "data")))


def _image(msg: Any, topic: str, t_ns: int) -> ImageRecord:
    encoding = str(get(msg, "encoding")).strip().lower()
    if encoding not in RAW_IMAGE_ENCODINGS:
        raise ReaderError(
            f"{topic} at t_ns={t_ns}: unsupported Image encoding {encoding!r} "
            f"(supported: {', '.join(RAW_IMAGE_ENCODINGS)})"
        )
    return ImageRecord(
        topic,
        t_ns,
        _header_ns(msg),
        encoding,
        int(get(msg, "width")),
        int(get(msg, "height")),
        int(get(msg, "step")),
        _bytes(get(msg, "data")),
    )


def _string(msg: Any, topic: str, t_ns: int) -> StringRecord:
    return StringRecord(topic, t_ns, None, str(get(msg, "data")))


def _multi_array(msg: Any, topic: str, t_ns: int) -> ArrayRecord:
    return ArrayRecord(topic, t_ns, None, _floats(get(msg, "data")))


def _scalar(msg: Any, topic: str, t_ns: int) -> ArrayRecord:
    return ArrayRecord(topic, t_ns, None, _floats([get(msg, "data")]))


def _bool(msg: Any, topic: str, t_ns: int) -> ArrayRecord:
    return ArrayRecord(topic, t_ns, None, _floats([1.0 if get(msg, "data") else 0.0]))


def _pose_values(pose: Any) -> np.ndarray:
    pos, rot = get(pose, "position"), get(pose, "orientation")
    return _floats([get(pos, "x"), get(pos, "y"), get(pos, "z")] + [get(rot, k) for k in "xyzw"])


def _pose(msg: Any, topic: str, t_ns: int) -> PoseRecord:
    return PoseRecord(topic, t_ns, None, "", _pose_values(msg))


def _pose_stamped(msg: Any, topic: str, t_ns: int) -> PoseRecord:
    frame_id = str(get(get(msg, "header"), "frame_id"))
    return PoseRecord(topic, t_ns, _header_ns(msg), frame_id, _pose_values(get(msg, "pose")))


CONVERTERS: dict[str, Callable[[Any, str, int], Record]] = {
    "sensor_msgs/msg/JointState": _joint_state,
    "sensor_msgs/msg/CompressedImage": _compressed_image,
    "sensor_msgs/msg/Image": _image,
    "std_msgs/msg/String": _string,
    "std_msgs/msg/Float64MultiArray": _multi_array,
    "std_msgs/msg/Float32MultiArray": _multi_array,
    "std_msgs/msg/Float64": _scalar,
    "std_msgs/msg/Float32": _scalar,
    "std_msgs/msg/Bool": _bool,  # 1.0 / 0.0 (e.g. an [episodes] marker)
    "geometry_msgs/msg/PoseStamped": _pose_stamped,
    "geometry_msgs/msg/Pose": _pose,
}
SUPPORTED_TYPES = tuple(sorted(CONVERTERS))


def is_supported(msgtype: str) -> bool:
    return normalize_type(msgtype) in CONVERTERS


def to_record(msgtype: str, msg: Any, topic: str, t_ns: int) -> Record:
    """Convert one decoded message received at ``t_ns`` on ``topic``.

    Raises ReaderError (without the file path, which the caller adds) for unsupported
    types, unsupported image encodings and messages missing fields.
    """
    convert = CONVERTERS.get(normalize_type(msgtype))
    if convert is None:
        raise ReaderError(f"{topic}: unsupported message type {msgtype} (supported: {', '.join(SUPPORTED_TYPES)})")
    try:
        return convert(msg, topic, t_ns)
    except (KeyError, AttributeError, TypeError, ValueError) as err:
        raise ReaderError(f"{topic} at t_ns={t_ns}: malformed {msgtype} message ({brief(err)})") from err
