from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.writer import IndexType
from mcap.writer import Writer as McapWriter

from prowam_data.readers import McapLogReader, ReaderError, StringRecord, open_log


@pytest.fixture(params=["mcap_ros2", "mcap_ros1", "mcap_json"])
def mcap(request, tmp_path: Path, samples, writers) -> Path:
    return writers[request.param](tmp_path / "ep.mcap", samples)


def test_reads_back_every_record_in_log_time_order(mcap: Path, samples, check) -> None:
    with open_log(mcap) as reader:
        assert isinstance(reader, McapLogReader) and reader.format == "mcap"
        check(list(reader.messages({s.topic for s in samples})), [s.expected for s in samples])
        check(list(reader.messages(["/grip"])), [s.expected for s in samples if s.topic == "/grip"])


def test_topics_from_summary(mcap: Path, samples) -> None:
    with open_log(mcap) as reader:
        topics = reader.topics()
    assert [t.name for t in topics] == sorted({s.topic for s in samples})
    for info in topics:
        mine = [s for s in samples if s.topic == info.name]
        assert (info.count, info.first_t_ns, info.last_t_ns) == (
            len(mine),
            mine[0].t_ns,
            mine[-1].t_ns,
        )
        assert info.supported and info.msgtype == mine[0].msgtype


def test_metadata_records_are_flattened(tmp_path: Path, samples, writers) -> None:
    path = writers["mcap_ros2"](tmp_path / "m.mcap", samples[:2], metadata={"robot": {"name": "arm", "dof": "7"}})
    with open_log(path) as reader:
        assert reader.metadata() == {"robot.name": "arm", "robot.dof": "7"}


def test_unindexed_file_without_summary_is_scanned(tmp_path: Path, samples, writers, check) -> None:
    task = [s for s in samples if s.topic == "/task"]
    shuffled = [task[2], task[0], task[1]]
    path = writers["mcap_json"](
        tmp_path / "raw.mcap",
        shuffled,
        use_chunking=False,
        use_statistics=False,
        index_types=IndexType.NONE,
        repeat_channels=False,
        repeat_schemas=False,
        use_summary_offsets=False,
    )
    with open_log(path) as reader:
        [info] = reader.topics()
        assert (info.count, info.first_t_ns, info.last_t_ns) == (3, task[0].t_ns, task[2].t_ns)
        check(list(reader.messages(["/task"])), [s.expected for s in task])


def test_truncated_mcap_is_an_error_not_partial_data(tmp_path: Path, samples, writers) -> None:
    path = writers["mcap_ros2"](tmp_path / "ep7.mcap", samples)
    data = path.read_bytes()
    for cut in (12, 200, len(data) // 2, len(data) - 5):
        path.write_bytes(data[:cut])
        with pytest.raises(ReaderError, match=r"ep7\.mcap: truncated or corrupt MCAP file \(mcap: ") as info:
            with open_log(path) as reader:
                reader.topics()
        assert "\n" not in str(info.value)


def test_missing_unsupported_and_undecodable_topics(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    with path.open("wb") as f:
        writer = McapWriter(f)
        writer.start("", "test")
        js = writer.register_schema("std_msgs/msg/String", "jsonschema", b"{}")
        info = writer.register_schema("sensor_msgs/msg/CameraInfo", "jsonschema", b"{}")
        proto = writer.register_schema("std_msgs/msg/String", "protobuf", b"")
        text = writer.register_channel("/text", "json", js)
        cam = writer.register_channel("/cam_info", "json", info)
        pb = writer.register_channel("/proto", "protobuf", proto)
        writer.add_message(text, 10, json.dumps({"data": "hi"}).encode(), 10)
        writer.add_message(text, 20, b"{not json", 20)
        writer.add_message(cam, 15, b"{}", 15)
        writer.add_message(pb, 16, b"\x08\x01", 16)
        writer.finish()
    with open_log(path) as reader:
        assert [(t.name, t.count, t.supported) for t in reader.topics()] == [
            ("/cam_info", 1, False),
            ("/proto", 1, False),
            ("/text", 2, True),
        ]
        with pytest.raises(ReaderError, match=r"not in log: /nope \(log has: /cam_info, /proto"):
            reader.messages(["/nope"])
        with pytest.raises(ReaderError, match="unsupported message type sensor_msgs/msg/CameraInfo"):
            reader.messages(["/cam_info"])
        with pytest.raises(ReaderError, match="no decoder for the serialization of /proto"):
            reader.messages(["/proto"])
        stream = reader.messages(["/text"])
        assert next(stream) == StringRecord("/text", 10, None, "hi")
        with pytest.raises(ReaderError, match=r"mixed\.mcap: cannot decode message #1 on /text"):
            next(stream)
