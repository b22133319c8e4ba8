from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from prowam_data.readers import (
    SUPPORTED_TYPES,
    ImageRecord,
    JointStateRecord,
    PoseRecord,
    ReaderError,
    normalize_type,
    to_record,
)
from prowam_data.readers.convert import get


def test_normalize_type() -> None:
    assert normalize_type("sensor_msgs/JointState") == "sensor_msgs/msg/JointState"
    assert normalize_type("sensor_msgs/msg/JointState") == "sensor_msgs/msg/JointState"
    assert normalize_type("test_msgs/srv/BasicTypes_Event") == "test_msgs/srv/BasicTypes_Event"
    assert len(SUPPORTED_TYPES) == 11  # std_msgs/Bool joined for [episodes] markers


def test_get_reads_attributes_and_keys() -> None:
    assert get({"sec": 1}, "sec", "secs") == 1
    assert get(SimpleNamespace(secs=2), "sec", "secs") == 2
    with pytest.raises(KeyError):
        get({}, "x")


def test_ros1_style_object_with_secs_nsecs() -> None:
    stamp = SimpleNamespace(secs=3, nsecs=7)
    msg = SimpleNamespace(
        header=SimpleNamespace(stamp=stamp, frame_id="f"),
        name=("a",),
        position=(1.0,),
        velocity=(),
        effort=[],
    )
    rec = to_record("sensor_msgs/JointState", msg, "/js", 11)
    assert isinstance(rec, JointStateRecord)
    assert rec.header_t_ns == 3_000_000_007 and rec.name == ("a",)
    assert rec.position.dtype == np.float64 and rec.velocity.shape == (0,)


def test_json_dict_pose_and_base64_bytes() -> None:
    header = {"stamp": {"sec": 1, "nsec": 2}, "frame_id": "map"}
    pose = {"position": {"x": 1, "y": 2, "z": 3}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
    rec = to_record("geometry_msgs/msg/PoseStamped", {"header": header, "pose": pose}, "/p", 5)
    assert isinstance(rec, PoseRecord) and rec.frame_id == "map"
    np.testing.assert_array_equal(rec.values, [1, 2, 3, 0, 0, 0, 1])
    img = {"header": header, "format": "png", "data": "AAEC"}
    assert to_record("sensor_msgs/msg/CompressedImage", img, "/c", 5).data == b"\x00\x01\x02"


@pytest.mark.parametrize(
    ("fmt", "encoding"),
    [("jpeg", "jpeg"), ("rgb8; jpeg compressed bgr8", "jpeg"), ("png", "png"), ("JPG", "jpeg")],
)
def test_compressed_formats(fmt: str, encoding: str) -> None:
    msg = {"header": {"stamp": {"sec": 0, "nanosec": 1}}, "format": fmt, "data": [1, 2]}
    rec = to_record("sensor_msgs/msg/CompressedImage", msg, "/c", 9)
    assert rec == ImageRecord("/c", 9, 1, encoding, 0, 0, 0, b"\x01\x02")


@pytest.mark.parametrize("fmt", ["16UC1; compressedDepth png", "theora", ""])
def test_unsupported_compressed_format(fmt: str) -> None:
    msg = {"header": {"stamp": {"sec": 0, "nanosec": 1}}, "format": fmt, "data": b""}
    with pytest.raises(ReaderError, match="unsupported CompressedImage format"):
        to_record("sensor_msgs/msg/CompressedImage", msg, "/c", 9)


def test_raw_image_bytes_from_numpy_and_bad_encoding() -> None:
    msg = {
        "header": {"stamp": {"sec": 0, "nanosec": 0}},
        "height": 1,
        "width": 2,
        "step": 2,
        "encoding": "mono8",
        "data": np.array([7, 8], np.uint8),
    }
    assert to_record("sensor_msgs/msg/Image", msg, "/i", 1).data == b"\x07\x08"
    with pytest.raises(ReaderError, match=r"/i at t_ns=1: unsupported Image encoding '16uc1'"):
        to_record("sensor_msgs/msg/Image", {**msg, "encoding": "16UC1"}, "/i", 1)


def test_nan_is_kept_and_scalars_become_arrays() -> None:
    rec = to_record("std_msgs/msg/Float64MultiArray", {"data": [1.0, float("nan")]}, "/a", 1)
    assert np.isnan(rec.values[1]) and rec.values.dtype == np.float64
    np.testing.assert_array_equal(to_record("std_msgs/Float32", {"data": 2.5}, "/f", 1).values, [2.5])


def test_unsupported_type_and_malformed_message() -> None:
    with pytest.raises(ReaderError, match="unsupported message type sensor_msgs/msg/CameraInfo"):
        to_record("sensor_msgs/msg/CameraInfo", {}, "/ci", 1)
    with pytest.raises(ReaderError, match="malformed std_msgs/msg/Float64MultiArray"):
        to_record("std_msgs/msg/Float64MultiArray", {"layout": {}}, "/a", 1)
    with pytest.raises(ReaderError, match="malformed"):
        to_record("std_msgs/msg/Float64", {"data": "abc"}, "/a", 1)
