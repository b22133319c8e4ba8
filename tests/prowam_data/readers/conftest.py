"""Real log files written in tmp_path with rosbags and mcap writers, plus expected records."""

from __future__ import annotations

import base64
import dataclasses
import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import pytest
import yaml
from mcap.writer import Writer as McapWriter
from mcap_ros1._vendor.genpy import dynamic as genpy_dynamic
from mcap_ros1.writer import Writer as Ros1McapWriter
from mcap_ros2.writer import Writer as Ros2McapWriter
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from prowam_data.readers import (
    ArrayRecord,
    ImageRecord,
    JointStateRecord,
    PoseRecord,
    Record,
    StringRecord,
)

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)
BASE_NS = 1_700_000_000_000_000_000


class Sample(NamedTuple):
    topic: str
    msgtype: str  # ROS2 style
    t_ns: int
    ros1: Any  # rosbags ROS1 dataclass
    ros2: Any  # rosbags ROS2 dataclass
    expected: Record


def jpeg_bytes(h: int = 8, w: int = 12) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (0, 0, 255)  # BGR red left half
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _msg(ts: Typestore, typename: str, **fields: Any) -> Any:
    return ts.types[typename](**fields)


def _header(ts: Typestore, stamp_ns: int, frame: str = "base") -> Any:
    stamp = _msg(ts, "builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    extra = {"seq": 0} if ts is TS1 else {}
    return _msg(ts, "std_msgs/msg/Header", stamp=stamp, frame_id=frame, **extra)


def _layout(ts: Typestore) -> Any:
    return _msg(ts, "std_msgs/msg/MultiArrayLayout", dim=[], data_offset=0)


def _pose(ts: Typestore, v: Sequence[float]) -> Any:
    return _msg(
        ts,
        "geometry_msgs/msg/Pose",
        position=_msg(ts, "geometry_msgs/msg/Point", x=v[0], y=v[1], z=v[2]),
        orientation=_msg(ts, "geometry_msgs/msg/Quaternion", x=v[3], y=v[4], z=v[5], w=v[6]),
    )


def _build(ts: Typestore, kind: str, i: int, stamp: int) -> tuple[Any, Record]:
    """One message of ``kind`` (index i) and the record a reader must yield for it."""
    f = np.float64
    if kind == "joints":
        pos, vel = np.array([0.1 * i, -0.2 * i], f), np.array([0.5, 0.25], f)
        msg = _msg(
            ts,
            "sensor_msgs/msg/JointState",
            header=_header(ts, stamp),
            name=["j1", "j2"],
            position=pos,
            velocity=vel,
            effort=np.array([], f),
        )
        return msg, JointStateRecord("/joints", 0, stamp, ("j1", "j2"), pos, vel, np.array([], f))
    if kind == "jpeg":
        data = jpeg_bytes()
        msg = _msg(
            ts,
            "sensor_msgs/msg/CompressedImage",
            header=_header(ts, stamp),
            format="rgb8; jpeg compressed bgr8",
            data=np.frombuffer(data, np.uint8),
        )
        return msg, ImageRecord("/cam/compressed", 0, stamp, "jpeg", 0, 0, 0, data)
    if kind == "raw":
        data = bytes(range(i, i + 20))  # 2 rows of 3 rgb8 pixels, step 10 (one padding byte)
        msg = _msg(
            ts,
            "sensor_msgs/msg/Image",
            header=_header(ts, stamp),
            height=2,
            width=3,
            encoding="rgb8",
            is_bigendian=0,
            step=10,
            data=np.frombuffer(data, np.uint8),
        )
        return msg, ImageRecord("/cam/raw", 0, stamp, "rgb8", 3, 2, 10, data)
    if kind == "task":
        return _msg(ts, "std_msgs/msg/String", data=f"pick {i}"), StringRecord("/task", 0, None, f"pick {i}")
    if kind == "action":
        vals = np.array([1.5 * i, np.nan, -3.0], f)
        msg = _msg(ts, "std_msgs/msg/Float64MultiArray", layout=_layout(ts), data=vals)
        return msg, ArrayRecord("/action", 0, None, vals)
    if kind == "grip":
        vals = np.array([0.25 * i], np.float32)
        msg = _msg(ts, "std_msgs/msg/Float32MultiArray", layout=_layout(ts), data=vals)
        return msg, ArrayRecord("/grip", 0, None, vals.astype(f))
    if kind == "speed":
        return _msg(ts, "std_msgs/msg/Float64", data=2.0 * i), ArrayRecord("/speed", 0, None, np.array([2.0 * i]))
    if kind == "force":
        return _msg(ts, "std_msgs/msg/Float32", data=0.5 * i), ArrayRecord("/force", 0, None, np.array([0.5 * i]))
    v = [1.0, 2.0, 3.0 + i, 0.0, 0.0, 0.0, 1.0]
    if kind == "pose":
        msg = _msg(
            ts,
            "geometry_msgs/msg/PoseStamped",
            header=_header(ts, stamp, "world"),
            pose=_pose(ts, v),
        )
        return msg, PoseRecord("/pose", 0, stamp, "world", np.array(v))
    assert kind == "target"
    return _pose(ts, v), PoseRecord("/target", 0, None, "", np.array(v))


KINDS = ("joints", "jpeg", "raw", "task", "action", "grip", "speed", "force", "pose", "target")


def make_samples(n: int = 3) -> list[Sample]:
    """n messages per kind, interleaved; receive times strictly increasing overall."""
    samples = []
    for i in range(n):
        for k, kind in enumerate(KINDS):
            t_ns = BASE_NS + (i * len(KINDS) + k) * 1_000_000
            ros1, expected = _build(TS1, kind, i, t_ns - 500)
            ros2, _ = _build(TS2, kind, i, t_ns - 500)
            expected = expected._replace(t_ns=t_ns)
            samples.append(Sample(expected.topic, type(ros2).__msgtype__, t_ns, ros1, ros2, expected))
    return samples


def write_ros1(path: Path, samples: Sequence[Sample]) -> Path:
    with Bag1Writer(path) as writer:
        conns = {}
        for s in samples:
            if s.topic not in conns:
                conns[s.topic] = writer.add_connection(s.topic, s.msgtype, typestore=TS1)
            writer.write(conns[s.topic], s.t_ns, TS1.serialize_ros1(s.ros1, s.msgtype))
    return path


def write_ros2(path: Path, samples: Sequence[Sample], storage: str = "sqlite3", custom: dict | None = None) -> Path:
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Bag2Writer(path, version=8, storage_plugin=plugin) as writer:
        for key, value in (custom or {}).items():
            writer.set_custom_data(key, value)
        conns = {}
        for s in samples:
            if s.topic not in conns:
                conns[s.topic] = writer.add_connection(s.topic, s.msgtype, typestore=TS2)
            writer.write(conns[s.topic], s.t_ns, TS2.serialize_cdr(s.ros2, s.msgtype))
    return path


def write_split_ros2(path: Path, parts: Sequence[Sequence[Sample]]) -> Path:
    """A rosbag2 sqlite3 bag split over several .db3 files, as ``ros2 bag record -b`` makes."""
    path.mkdir()
    infos = []
    for k, part in enumerate(parts):
        part_dir = write_ros2(path.parent / f"{path.name}_part{k}", part)
        db3 = next(part_dir.glob("*.db3"))
        shutil.move(db3, path / f"{path.name}_{k}.db3")
        infos.append(yaml.safe_load((part_dir / "metadata.yaml").read_text()))
    meta = infos[0]["rosbag2_bagfile_information"]
    counts: dict[str, int] = {}
    for info in infos:
        for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
            counts[t["topic_metadata"]["name"]] = counts.get(t["topic_metadata"]["name"], 0) + t["message_count"]
    topics = {}
    for info in infos:
        for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
            topics[t["topic_metadata"]["name"]] = {
                **t,
                "message_count": counts[t["topic_metadata"]["name"]],
            }
    meta["topics_with_message_count"] = list(topics.values())
    meta["relative_file_paths"] = [f"{path.name}_{k}.db3" for k in range(len(parts))]
    meta["message_count"] = sum(counts.values())
    meta["files"] = []
    (path / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": meta}))
    return path


def write_mcap_ros2(path: Path, samples: Sequence[Sample], metadata: dict | None = None) -> Path:
    with path.open("wb") as f:
        writer = Ros2McapWriter(f, chunk_size=2048)
        schemas = {}
        for s in samples:
            if s.msgtype not in schemas:
                text = TS2.generate_msgdef(s.msgtype, ros_version=2)[0]
                schemas[s.msgtype] = writer.register_msgdef(s.msgtype, text)
            writer.write_message(s.topic, schemas[s.msgtype], to_plain(s.ros2), log_time=s.t_ns)
        for name, data in (metadata or {}).items():
            writer.add_metadata(name, data)
        writer.finish()
    return path


def write_mcap_ros1(path: Path, samples: Sequence[Sample]) -> Path:
    classes: dict[str, Any] = {}
    with path.open("wb") as f:
        writer = Ros1McapWriter(f)
        for s in samples:
            ros1_name = s.msgtype.replace("/msg/", "/")
            if ros1_name not in classes:
                text = TS1.generate_msgdef(s.msgtype)[0]
                classes[ros1_name] = genpy_dynamic.generate_dynamic(ros1_name, text)[ros1_name]
            msg = classes[ros1_name]()
            msg.deserialize(bytes(TS1.serialize_ros1(s.ros1, s.msgtype)))
            writer.write_message(s.topic, msg, log_time=s.t_ns)
        writer.finish()
    return path


def to_plain(msg: Any, for_json: bool = False) -> Any:
    """A rosbags message as nested dicts and lists; uint8 arrays as bytes (base64 for JSON)."""
    if dataclasses.is_dataclass(msg):
        return {f.name: to_plain(getattr(msg, f.name), for_json) for f in dataclasses.fields(msg)}
    if isinstance(msg, np.ndarray) and msg.dtype == np.uint8:
        return base64.b64encode(msg.tobytes()).decode() if for_json else msg.tobytes()
    if isinstance(msg, np.ndarray | list):
        return [to_plain(x, for_json) for x in msg]
    return msg.item() if isinstance(msg, np.generic) else msg


def write_mcap_json(path: Path, samples: Sequence[Sample], **writer_kw: Any) -> Path:
    with path.open("wb") as f:
        writer = McapWriter(f, **writer_kw)
        writer.start("", "prowam-tests")
        channels: dict[str, int] = {}
        for s in samples:
            if s.topic not in channels:
                schema = writer.register_schema(s.msgtype, "jsonschema", b'{"type": "object"}')
                channels[s.topic] = writer.register_channel(s.topic, "json", schema)
            data = json.dumps(to_plain(s.ros2, for_json=True)).encode()
            writer.add_message(channels[s.topic], s.t_ns, data, s.t_ns)
        writer.finish()
    return path


def assert_records_equal(got: Sequence[Record], want: Sequence[Record]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert type(g) is type(w), (g, w)
        for name, a, b in zip(w._fields, g, w, strict=True):
            if isinstance(b, np.ndarray):
                assert isinstance(a, np.ndarray) and a.dtype == np.float64, (name, g)
                np.testing.assert_array_equal(a, b, err_msg=f"{name} of {g}")
            else:
                assert a == b and type(a) is type(b), (name, a, b)


@pytest.fixture
def samples() -> list[Sample]:
    return make_samples()


@pytest.fixture
def writers() -> dict[str, Callable[..., Path]]:
    return {
        "ros1": write_ros1,
        "ros2": write_ros2,
        "split": write_split_ros2,
        "mcap_ros2": write_mcap_ros2,
        "mcap_ros1": write_mcap_ros1,
        "mcap_json": write_mcap_json,
    }


@pytest.fixture
def check() -> Callable[[Sequence[Record], Sequence[Record]], None]:
    return assert_records_equal
