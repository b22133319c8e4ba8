"""Write messages given as plain dicts to ROS1 bags, ROS2 bags (sqlite3, mcap) and MCAP.

Used by the sample-data generator, the tests and the benchmarks, so that every log
they read was written by the same real writers users' logs come from (rosbags'
ROS1 and rosbag2 writers, mcap_ros2's MCAP writer). Messages are ROS2-style dicts:
``{"header": {"stamp": {"sec", "nanosec"}, "frame_id"}, ...}``; ROS1 headers get
their ``seq`` from the message's ``seq``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap", "mcap-json")
# Optional log compression per format (the writers' own options).
COMPRESSIONS: dict[str, tuple[str, ...]] = {
    "ros1": ("bz2", "lz4"),  # compressed chunks
    "ros2-sqlite3": ("file", "message"),  # zstd, rosbag2's file and message modes
    "ros2-mcap": ("file", "message"),
}


@dataclass(frozen=True)
class LogMessage:
    """One message, format-neutral: a ROS2-style dict plus its receive time."""

    t_ns: int  # receive (log) time
    topic: str
    msg: dict[str, Any]
    seq: int = 0


def stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def header(t_ns: int, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


def f64_array(values: Sequence[float]) -> dict[str, Any]:
    return {"layout": {"dim": [], "data_offset": 0}, "data": [float(v) for v in values]}


def to_rosbags(typestore: Any, msgtype: str, msg: dict[str, Any], seq: int, ros1: bool) -> Any:
    """A neutral message dict -> the rosbags message object of ``typestore``."""
    types = typestore.types

    def build(typename: str, value: dict[str, Any]) -> Any:
        cls = types[typename]
        kwargs: dict[str, Any] = {}
        for name, (kind, sub) in _fields(typestore, typename):
            if name == "seq" and typename == "std_msgs/msg/Header":
                kwargs[name] = seq
                continue
            raw = value.get(name, _default(kind, sub))
            kwargs[name] = _convert(kind, sub, raw)
        return cls(**kwargs)

    def _convert(kind: int, sub: Any, raw: Any) -> Any:
        if kind == 2:  # NAME: a nested message
            return build(sub, raw)
        if kind in (3, 4):  # ARRAY / SEQUENCE
            elem_kind, elem = sub[0]
            if elem_kind == 1 and elem[0] not in ("string",):  # numeric base type -> numpy
                dtype = _NUMPY[elem[0]]
                if isinstance(raw, bytes | bytearray):
                    return np.frombuffer(raw, dtype=dtype).copy()
                return np.asarray(raw, dtype=dtype)
            return [_convert(elem_kind, elem, v) for v in raw]
        return raw

    if ros1 and msgtype == "std_msgs/msg/Header":
        raise ValueError("write the message that holds the header, not the header itself")
    return build(msgtype, msg)


_NUMPY = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def _fields(typestore: Any, typename: str) -> list[tuple[str, tuple[int, Any]]]:
    return [(name, (int(desc[0]), desc[1])) for name, desc in typestore.fielddefs[typename][1]]


def _default(kind: int, sub: Any) -> Any:
    if kind == 2:
        return {}
    if kind in (3, 4):
        return []
    if kind == 1:
        return "" if sub[0] == "string" else 0
    return 0


def write_log(
    path: Path,
    fmt: str,
    types: Mapping[str, str],
    messages: Iterable[LogMessage],
    metadata: Mapping[str, str] | None = None,
    compression: str | None = None,
) -> Path:
    """Write ``messages`` (sorted by ``t_ns``) as one log of format ``fmt``; returns its path.

    ``types`` maps each topic to its ROS2 type name (``sensor_msgs/msg/JointState``).
    ``fmt``: ros1 (``.bag`` file), ros2-sqlite3 / ros2-mcap (bag directory), mcap
    (ros2msg schemas, CDR) or mcap-json (JSON schemas, JSON messages).
    ``compression`` (None: uncompressed, MCAP files zstd-chunked as always): ``bz2`` or
    ``lz4`` chunks for ros1; ``file`` or ``message`` (zstd, rosbag2's two modes) for ros2.
    """
    from rosbags.typesys import Stores, get_typestore

    if fmt not in FORMATS:
        raise ValueError(f"unknown log format {fmt!r}; expected one of {FORMATS}")
    allowed = COMPRESSIONS.get(fmt, ())
    if compression is not None and compression not in allowed:
        raise ValueError(f"compression {compression!r} is not available for {fmt!r}; expected one of {allowed}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer as Ros1Writer

        ts1 = get_typestore(Stores.ROS1_NOETIC)
        bag1 = Ros1Writer(path)
        if compression is not None:
            bag1.set_compression(Ros1Writer.CompressionFormat[compression.upper()])
        with bag1 as w1:
            conns1 = {t: w1.add_connection(t, ty, typestore=ts1, callerid="/prowam") for t, ty in types.items()}
            for m in messages:
                obj = to_rosbags(ts1, types[m.topic], m.msg, m.seq, ros1=True)
                w1.write(conns1[m.topic], m.t_ns, ts1.serialize_ros1(obj, types[m.topic]))
        return path
    if fmt in ("ros2-sqlite3", "ros2-mcap"):
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
        from rosbags.rosbag2 import Writer as Ros2Writer

        ts2 = get_typestore(Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite3" else StoragePlugin.MCAP
        bag2 = Ros2Writer(path, version=8, storage_plugin=plugin)
        if compression is not None:
            bag2.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
        with bag2 as w2:
            for k, v in (metadata or {}).items():
                w2.set_custom_data(k, v)
            conns2 = {t: w2.add_connection(t, ty, typestore=ts2) for t, ty in types.items()}
            for m in messages:
                obj = to_rosbags(ts2, types[m.topic], m.msg, m.seq, ros1=False)
                w2.write(conns2[m.topic], m.t_ns, ts2.serialize_cdr(obj, types[m.topic]))
        return path
    if fmt == "mcap":
        from mcap_ros2.writer import Writer as McapRos2Writer

        ts2 = get_typestore(Stores.ROS2_HUMBLE)
        with path.open("wb") as fh:
            writer = McapRos2Writer(fh)
            schemas = {
                ty: writer.register_msgdef(ty, ts2.generate_msgdef(ty, ros_version=2)[0])
                for ty in sorted(set(types.values()))
            }
            if metadata:
                writer.add_metadata("prowam", dict(metadata))
            for m in messages:
                writer.write_message(
                    m.topic, schemas[types[m.topic]], m.msg, log_time=m.t_ns, publish_time=m.t_ns, sequence=m.seq
                )
            writer.finish()
        return path
    if fmt == "mcap-json":
        from mcap.writer import Writer as McapWriter

        with path.open("wb") as fh:
            writer = McapWriter(fh)
            writer.start(profile="", library="prowam")
            channels: dict[str, int] = {}
            for topic, ty in types.items():
                schema = writer.register_schema(ty, "jsonschema", json.dumps({"type": "object"}).encode())
                channels[topic] = writer.register_channel(topic, "json", schema)
            if metadata:
                writer.add_metadata("prowam", dict(metadata))
            for m in messages:
                writer.add_message(channels[m.topic], m.t_ns, json.dumps(_jsonable(m.msg)).encode(), m.t_ns, m.seq)
            writer.finish()
        return path
    raise AssertionError(fmt)  # unreachable: fmt was checked against FORMATS


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, bytes | bytearray):
        import base64

        return base64.b64encode(value).decode()
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
