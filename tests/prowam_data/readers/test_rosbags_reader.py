from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_typestore

from prowam_data.readers import ReaderError, RosbagsReader, StringRecord, open_log

TS2 = get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(params=["ros1", "ros2-sqlite3", "ros2-mcap", "split"])
def bag(request, tmp_path: Path, samples, writers) -> tuple[Path, str]:
    kind = request.param
    if kind == "ros1":
        return writers["ros1"](tmp_path / "ep.bag", samples), "ros1"
    if kind == "split":
        return writers["split"](tmp_path / "ep", [samples[:13], samples[13:]]), "ros2-sqlite3"
    storage = kind.split("-")[1]
    return writers["ros2"](tmp_path / "ep", samples, storage=storage), kind


def test_reads_back_every_record_in_order(bag, samples, check) -> None:
    path, fmt = bag
    with open_log(path) as reader:
        assert isinstance(reader, RosbagsReader) and reader.format == fmt
        got = list(reader.messages({s.topic for s in samples}))
    check(got, [s.expected for s in samples])


def test_topics_counts_and_times(bag, samples) -> None:
    path, _ = bag
    with open_log(path) as reader:
        topics = reader.topics()
    assert [t.name for t in topics] == sorted({s.topic for s in samples})
    for info in topics:
        mine = [s for s in samples if s.topic == info.name]
        assert info.count == len(mine) and info.supported
        assert (info.first_t_ns, info.last_t_ns) == (mine[0].t_ns, mine[-1].t_ns)
        assert info.msgtype == mine[0].msgtype and info.rate_hz > 0
    if path.is_dir():  # counts are the bag's own metadata counts
        meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        want = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
        assert {t.name: t.count for t in topics} == want


def test_split_bag_has_several_files(tmp_path: Path, samples, writers) -> None:
    path = writers["split"](tmp_path / "ep", [samples[:10], samples[10:20], samples[20:]])
    assert len(list(path.glob("*.db3"))) == 3
    with open_log(path) as reader:
        assert [r.t_ns for r in reader.messages(["/joints"])] == [s.t_ns for s in samples if s.topic == "/joints"]


def test_yields_only_requested_topics(bag, samples, check) -> None:
    path, _ = bag
    with open_log(path) as reader:
        got = list(reader.messages(["/task", "/pose"]))
    check(got, [s.expected for s in samples if s.topic in ("/task", "/pose")])


def test_out_of_order_writes_come_back_sorted_and_ties_stable(tmp_path: Path, writers, samples) -> None:
    t0 = samples[0].t_ns
    task = [s for s in samples if s.topic == "/task"]
    shuffled = [
        task[2]._replace(t_ns=t0 + 50),
        task[0]._replace(t_ns=t0 + 10),
        task[1]._replace(t_ns=t0 + 10),
    ]
    path = writers["ros1"](tmp_path / "ooo.bag", shuffled)
    with open_log(path) as reader:
        got = list(reader.messages(["/task"]))
    assert [(r.t_ns, r.text) for r in got] == [
        (t0 + 10, "pick 0"),
        (t0 + 10, "pick 1"),
        (t0 + 50, "pick 2"),
    ]


def test_ros1_bag_without_bag_suffix(tmp_path: Path, samples, writers, check) -> None:
    path = writers["ros1"](tmp_path / "ep.bag", samples)
    renamed = path.rename(tmp_path / "episode_3")
    with open_log(renamed) as reader:
        assert reader.format == "ros1"
        check(list(reader.messages(["/task"])), [s.expected for s in samples if s.topic == "/task"])


def test_custom_data_metadata_and_message_compression(tmp_path: Path, samples) -> None:
    path = tmp_path / "zbag"
    writer = Bag2Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with writer:
        writer.set_custom_data("operator", "ada")
        conn = writer.add_connection("/task", "std_msgs/msg/String", typestore=TS2)
        for s in samples[:3]:
            writer.write(
                conn,
                s.t_ns,
                TS2.serialize_cdr(TS2.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"),
            )
    with open_log(path) as reader:
        assert reader.metadata() == {"operator": "ada"}
        assert [r.text for r in reader.messages(["/task"])] == ["x"] * 3


def test_missing_and_unsupported_topics(tmp_path: Path, samples) -> None:
    path = tmp_path / "bag"
    info = TS2.types["sensor_msgs/msg/RegionOfInterest"](x_offset=1, y_offset=2, height=3, width=4, do_rectify=False)
    with Bag2Writer(path, version=8) as writer:
        conn = writer.add_connection("/roi", "sensor_msgs/msg/RegionOfInterest", typestore=TS2)
        writer.write(conn, 5, TS2.serialize_cdr(info, "sensor_msgs/msg/RegionOfInterest"))
    with open_log(path) as reader:
        assert [(t.name, t.count, t.supported) for t in reader.topics()] == [("/roi", 1, False)]
        with pytest.raises(ReaderError, match=r"topic\(s\) not in log: /joints \(log has: /roi\)"):
            reader.messages(["/joints", "/roi"])
        with pytest.raises(ReaderError, match="unsupported message type sensor_msgs/msg/RegionOfInterest on /roi"):
            reader.messages(["/roi"])


def test_unsupported_image_encoding_fails_while_reading(tmp_path: Path, samples, writers) -> None:
    raw = [s for s in samples if s.topic == "/cam/raw"]
    raw[1].ros1.encoding = "bayer_rggb8"
    path = writers["ros1"](tmp_path / "bayer.bag", raw)
    with open_log(path) as reader:
        stream = reader.messages(["/cam/raw"])
        assert next(stream).encoding == "rgb8"
        with pytest.raises(
            ReaderError,
            match=r"bayer\.bag: /cam/raw at t_ns=\d+: unsupported Image "
            r"encoding 'bayer_rggb8' \(supported: rgb8, bgr8",
        ):
            next(stream)


def test_corrupt_message_bytes_name_topic_and_index(tmp_path: Path) -> None:
    path = tmp_path / "bad"
    with Bag2Writer(path, version=8) as writer:
        conn = writer.add_connection("/task", "std_msgs/msg/String", typestore=TS2)
        writer.write(
            conn,
            1,
            TS2.serialize_cdr(TS2.types["std_msgs/msg/String"](data="ok"), "std_msgs/msg/String"),
        )
        writer.write(conn, 2, b"\x00\x01\x00\x00\xff\xff\xff\x7fjunk")
    with open_log(path) as reader:
        stream = reader.messages(["/task"])
        assert next(stream) == StringRecord("/task", 1, None, "ok")
        with pytest.raises(ReaderError, match=r"bad: cannot decode message #1 on /task"):
            next(stream)


def test_truncated_ros1_bag(tmp_path: Path, samples, writers) -> None:
    path = writers["ros1"](tmp_path / "ep3.bag", samples)
    data = path.read_bytes()
    for cut in (200, len(data) // 2, len(data) - 3):
        path.write_bytes(data[:cut])
        with pytest.raises(
            ReaderError,
            match=r"ep3\.bag: truncated, unindexed or corrupt ROS1 bag "
            r"\(rosbags: .*\)$",
        ):
            open_log(path)


@pytest.mark.parametrize("yaml_text", ["rosbag2_bagfile_information: [1, 2", "just a string", "", "a: 1"])
def test_bad_metadata_yaml(tmp_path: Path, samples, writers, yaml_text: str) -> None:
    path = writers["ros2"](tmp_path / "ep", samples)
    (path / "metadata.yaml").write_text(yaml_text)
    with pytest.raises(ReaderError, match=r"ep: bad rosbag2 bag \(rosbags: .*\)$") as info:
        open_log(path)
    assert "\n" not in str(info.value)


def test_corrupt_sqlite_file(tmp_path: Path, samples, writers) -> None:
    path = writers["ros2"](tmp_path / "ep", samples)
    db3 = next(path.glob("*.db3"))
    db3.write_bytes(b"SQLite format 3\x00" + np.random.default_rng(1).bytes(4096))
    with pytest.raises(ReaderError, match=r"ep: bad rosbag2 bag \(rosbags: "):
        open_log(path)


def test_bare_db3_is_refused(tmp_path: Path, samples, writers) -> None:
    path = writers["ros2"](tmp_path / "ep", samples)
    with pytest.raises(ReaderError, match="bare SQLite .db3 file"):
        open_log(next(path.glob("*.db3")))


def test_close_is_idempotent(tmp_path: Path, samples, writers) -> None:
    reader = open_log(writers["ros1"](tmp_path / "ep.bag", samples))
    with reader:
        pass
    reader.close()
