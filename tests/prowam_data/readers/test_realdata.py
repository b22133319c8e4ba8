"""Real logs from rosbag2's and jsk_pr2eus's test data, copied from shared/realdata."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from rosbags.rosbag1 import Reader as Bag1Reader

from prowam_data.readers import ReaderError, find_logs, open_log

REALDATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "realdata"
ROS1_BAGS = ("pr1012_camera_info.bag", "pr1040_camera_info.bag")
# rosbag2's own fixture for a bag whose serialization format is not CDR: listed from its
# metadata.yaml, but reading messages is refused.
UNDECODABLE = {"mcap_wrong_rmw_test"}


@pytest.fixture(scope="module")
def realdata(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not REALDATA.is_dir():
        pytest.skip(f"{REALDATA} not present")
    dst = tmp_path_factory.mktemp("realdata") / "realdata"
    shutil.copytree(REALDATA, dst)  # sqlite may want to write next to the .db3 files
    return dst


def test_every_ros2_bag_lists_the_counts_of_its_metadata(realdata: Path) -> None:
    bags = sorted(p.parent for p in (realdata / "ros2-rosbag2").glob("*/metadata.yaml"))
    assert len(bags) >= 7
    for bag in bags:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        want = {
            t["topic_metadata"]["name"]: (t["topic_metadata"]["type"], t["message_count"])
            for t in meta["topics_with_message_count"]
        }
        with open_log(bag) as reader:
            assert reader.format == f"ros2-{meta['storage_identifier']}"
            topics = reader.topics()
            assert {t.name: (t.msgtype, t.count) for t in topics} == want, bag.name
            if bag.name in UNDECODABLE:
                assert not any(t.supported for t in topics)
                with pytest.raises(ReaderError, match="unsupported message type test_msgs"):
                    reader.messages([topics[0].name])
                continue
            assert all((t.first_t_ns is None) == (t.count == 0) for t in topics)
            supported = [t.name for t in topics if t.supported]
            assert sum(1 for _ in reader.messages(supported)) == sum(t.count for t in topics if t.supported)


def test_string_topics_of_real_ros2_bags(realdata: Path) -> None:
    for name in ("sqlite3_talker", "mcap_talker"):
        with open_log(realdata / "ros2-rosbag2" / name) as reader:
            texts = [r.text for r in reader.messages(["/topic"])]
        assert texts == [f"Hello, world! {i}" for i in range(10)]
    with open_log(realdata / "ros2-rosbag2" / "mcap_wbag") as reader:  # split over 5 files
        stamps = [r.t_ns for r in reader.messages(["AAA", "HHH"])]
    assert len(stamps) == 804 + 726 and stamps == sorted(stamps)


def test_both_ros1_bags_open_and_counts_match_iteration(realdata: Path) -> None:
    for name in ROS1_BAGS:
        path = realdata / "ros1-jsk_pr2eus" / name
        with open_log(path) as reader:
            topics = reader.topics()
        with Bag1Reader(path) as bag:
            iterated: dict[str, int] = {}
            for conn, _, _ in bag.messages():
                iterated[conn.topic] = iterated.get(conn.topic, 0) + 1
        assert topics and all(t.count > 0 for t in topics)
        assert {t.name: t.count for t in topics} == iterated
        assert {t.msgtype for t in topics} == {"sensor_msgs/msg/CameraInfo"}
        assert not any(t.supported for t in topics)


def test_find_logs_over_realdata(realdata: Path) -> None:
    found = find_logs([realdata])
    names = [p.name for p in found]
    assert set(ROS1_BAGS) <= set(names) and "sqlite3_talker" in names
    assert not any(p.suffix in (".db3", ".mcap") for p in found)
