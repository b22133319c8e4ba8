"""Tests for the deterministic sample-data generator (sample_data/generate.py)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

REPO = Path(__file__).resolve().parents[2]
GENERATOR = REPO / "sample_data" / "generate.py"
COMMITTED_GT = REPO / "sample_data" / "ground_truth.json"
EPISODES = 2
SCALE = 0.5
CAM_TOPIC = "/camera/color/image_raw/compressed"


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("prowam_sample_data_generate", GENERATOR)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses need the module to be registered
    spec.loader.exec_module(module)
    return module


gen = _load_generator()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    out_a = tmp_path_factory.mktemp("run_a")
    out_b = tmp_path_factory.mktemp("run_b")
    for out in (out_a, out_b):
        argv = ["--out", str(out), "--episodes", str(EPISODES), "--seed", "0"]
        assert gen.main([*argv, "--duration-scale", str(SCALE)]) == 0
    return out_a, out_b


@pytest.fixture(scope="module")
def gt(runs: tuple[Path, Path]) -> dict[str, Any]:
    return json.loads((runs[0] / "ground_truth.json").read_text())


def _rosbag_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _mcap_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (channel.topic, msg.log_time, bytes(msg.data))
            for _, channel, msg in reader.iter_messages(log_time_order=True)
        ]


def _counts(msgs: list[tuple[str, int, bytes]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for topic, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    return counts


def _episode_paths(out: Path, name: str) -> tuple[Path, Path, Path]:
    return (
        out / "ros1" / f"{name}.bag",
        out / "ros2_sqlite3" / name,
        out / "mcap" / f"{name}.mcap",
    )


def test_outputs_and_counts(runs: tuple[Path, Path], gt: dict[str, Any]) -> None:
    assert [e["name"] for e in gt["episodes"]] == ["episode_000", "episode_001"]
    for ep in gt["episodes"]:
        ros1, ros2, mcap = _episode_paths(runs[0], ep["name"])
        c1 = _counts(_rosbag_messages(ros1))
        c2 = _counts(_rosbag_messages(ros2))
        c3 = _counts(_mcap_messages(mcap))
        # Same topics and counts in all three formats, as recorded in the ground truth
        assert c1 == c2 == c3 == ep["message_counts"]
        assert set(c1) == set(gt["topics"])
        with mcap.open("rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert meta["prowam"] == {"episode": ep["name"].removeprefix("episode_")}


def test_determinism(runs: tuple[Path, Path]) -> None:
    out_a, out_b = runs
    assert (out_a / "ground_truth.json").read_bytes() == (out_b / "ground_truth.json").read_bytes()
    for i in range(EPISODES):
        ros1_a, ros2_a, mcap_a = _episode_paths(out_a, f"episode_{i:03d}")
        ros1_b, ros2_b, mcap_b = _episode_paths(out_b, f"episode_{i:03d}")
        assert ros1_a.read_bytes() == ros1_b.read_bytes()
        assert mcap_a.read_bytes() == mcap_b.read_bytes()
        # sqlite files may differ at the byte level: compare the message contents
        assert _rosbag_messages(ros2_a) == _rosbag_messages(ros2_b)
        assert (ros2_a / "metadata.yaml").read_text() == (ros2_b / "metadata.yaml").read_text()


def test_same_messages_across_formats(runs: tuple[Path, Path]) -> None:
    ros1, ros2, mcap = _episode_paths(runs[0], "episode_000")
    m1, m2, m3 = _rosbag_messages(ros1), _rosbag_messages(ros2), _mcap_messages(mcap)
    # Same receive times everywhere, byte-identical CDR in sqlite3 and MCAP
    assert [(t, s) for t, s, _ in m1] == [(t, s) for t, s, _ in m2] == [(t, s) for t, s, _ in m3]
    assert m2 == m3


def _joint_states(bag: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    stamps, qs, names = [], [], []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/joint_states"]
        for c, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, c.msgtype)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            qs.append(np.asarray(msg.position, dtype=float))
            names = list(msg.name)
    return np.array(stamps), np.array(qs), names


def test_fk_matches_ground_truth_path(runs: tuple[Path, Path], gt: dict[str, Any]) -> None:
    model, data = gen.load_panda()
    fid = model.getFrameId(gt["robot"]["ee_frame"])
    for ep in gt["episodes"]:
        stamps, qs, names = _joint_states(_episode_paths(runs[0], ep["name"])[0])
        assert names == gt["robot"]["arm_joints"] + gt["robot"]["finger_joints"]
        # Ground-truth TCP path: min-jerk between the recorded waypoints
        waypoints = [
            gen.Waypoint(
                w["name"],
                round(w["t_s"] * 1e9 / gen.TICK_NS),
                pin.XYZQUATToSE3(np.array([*w["position"], *w["quaternion_xyzw"]])),
            )
            for w in ep["tcp_waypoints"]
        ]
        max_err = 0.0
        for stamp, q in zip(stamps, qs, strict=True):
            tick = (stamp - ep["start_t_ns"]) / gen.TICK_NS
            pin.framesForwardKinematics(model, data, q)
            p_des = gen.tcp_path(waypoints, tick).translation
            max_err = max(max_err, float(np.linalg.norm(data.oMf[fid].translation - p_des)))
        assert max_err < 1e-3, max_err
        # Finger joints follow the gripper width (each = width / 2)
        assert np.allclose(qs[:, 7], qs[:, 8])
        assert qs[0, 7] == pytest.approx(0.04)
        assert qs[:, 7].min() == pytest.approx(gen.CUBE_SIZE / 2)
        # The cube lies between the fingers at the first close command
        k_close = int(np.searchsorted(stamps, ep["gripper_close_t_ns"], side="right")) - 1
        pin.framesForwardKinematics(model, data, qs[k_close])
        tcp = data.oMf[fid].translation
        assert np.linalg.norm(tcp - np.array(ep["cube_position"])) < 0.01
        # ... and the TCP is above the plate when the gripper opens
        k_open = int(np.searchsorted(stamps, ep["gripper_open_t_ns"], side="right")) - 1
        pin.framesForwardKinematics(model, data, qs[k_open])
        tcp = data.oMf[fid].translation
        assert np.linalg.norm(tcp[:2] - np.array(ep["plate_position"][:2])) < 0.01


def test_gripper_commands_and_stages(runs: tuple[Path, Path], gt: dict[str, Any]) -> None:
    for ep in gt["episodes"]:
        stages = ep["stages"]
        assert [s["stage"] for s in stages] == [
            "approach",
            "grasp",
            "transport",
            "place",
            "retreat",
        ]
        # Contiguous, covering [0, duration]
        assert stages[0]["start_s"] == 0.0
        assert stages[-1]["end_s"] == pytest.approx(ep["duration_s"])
        for s0, s1 in zip(stages[:-1], stages[1:], strict=True):
            assert s0["end_s"] == pytest.approx(s1["start_s"])
            assert s0["start_s"] < s0["end_s"]
        assert ep["gripper_close_t_ns"] < ep["gripper_open_t_ns"]
        assert ep["gripper_close_t_s"] == pytest.approx((ep["gripper_close_t_ns"] - ep["start_t_ns"]) * 1e-9)
        # The recorded close/open times are the receive times of the first such commands
        with AnyReader([_episode_paths(runs[0], ep["name"])[0]]) as reader:
            conns = [c for c in reader.connections if c.topic == "/gripper/command"]
            cmds = [
                (t, float(reader.deserialize(raw, c.msgtype).data[0]))
                for c, t, raw in reader.messages(connections=conns)
            ]
        first_close = next(t for t, w in cmds if w == 0.0)
        first_open_after = next(t for t, w in cmds if w > 0.0 and t > first_close)
        assert first_close == ep["gripper_close_t_ns"]
        assert first_open_after == ep["gripper_open_t_ns"]
        assert cmds[0][1] == pytest.approx(0.08)


def test_images_show_scene_colours(runs: tuple[Path, Path], gt: dict[str, Any]) -> None:
    ep = gt["episodes"][0]
    with AnyReader([_episode_paths(runs[0], ep["name"])[1]]) as reader:
        conns = [c for c in reader.connections if c.topic == CAM_TOPIC]
        c, t, raw = next(iter(reader.messages(connections=conns)))
        msg = reader.deserialize(raw, c.msgtype)
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    assert msg.format == "jpeg"
    assert 25_000_000 <= t - stamp <= 35_000_000
    rgb = cv2.cvtColor(cv2.imdecode(msg.data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    size = gt["camera"]["width"]
    assert rgb.shape == (gt["camera"]["height"], size, 3)
    # The decoded JPEG shows the cube and plate in their named colours (RGB, not BGR)
    for key, min_pixels in (("cube_color_rgb", 4), ("plate_color_rgb", 20)):
        dist = np.linalg.norm(rgb.astype(float) - np.array(ep[key], dtype=float), axis=2)
        assert int((dist < 45).sum()) >= min_pixels, key


def _assert_close(a: Any, b: Any, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, abs=1e-6), path
    else:
        assert a == b, path


@pytest.mark.skipif(not COMMITTED_GT.is_file(), reason="no committed sample_data/ground_truth.json")
def test_committed_ground_truth_matches(tmp_path: Path) -> None:
    committed = json.loads(COMMITTED_GT.read_text())
    fresh = gen.generate(tmp_path, episodes=1, seed=committed["seed"], duration_scale=committed["duration_scale"])
    fresh = json.loads(json.dumps(fresh))  # same JSON types as the committed file
    for key in ("camera", "robot", "topics", "palette", "seed", "epoch_base_ns"):
        _assert_close(committed[key], fresh[key], key)
    _assert_close(committed["episodes"][0], fresh["episodes"][0], "episodes[0]")


def test_committed_sample_within_issue_2_limits() -> None:
    """At most 25 MB in all and 8 MB a file; the same >= 10 episodes in the three formats;
    joint topics at >= 50 Hz; the ROS1 and rosbag2 logs compressed (how 40 episodes fit)."""
    files = [p for p in (REPO / "sample_data").rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) <= 25_000_000
    assert max(p.stat().st_size for p in files) <= 8_000_000
    committed = json.loads(COMMITTED_GT.read_text())
    names = [e["name"] for e in committed["episodes"]]
    assert len(names) >= 10
    sample = REPO / "sample_data"
    assert sorted(p.stem for p in (sample / "ros1").glob("*.bag")) == names
    assert sorted(p.stem for p in (sample / "mcap").glob("*.mcap")) == names
    assert sorted(p.name for p in (sample / "ros2_sqlite3").iterdir()) == names
    for topic in ("/joint_states", "/joint_command"):
        assert committed["topics"][topic]["rate_hz"] >= 50
    assert gen.COMPRESSION == {"ros1": "bz2", "ros2-sqlite3": "file"}
    bag = (sample / "ros1" / f"{names[0]}.bag").read_bytes()
    assert b"compression=bz2" in bag and b"compression=none" not in bag
    assert (sample / "ros2_sqlite3" / names[0] / f"{names[0]}.db3.zstd").is_file()


def test_formats_option_writes_only_the_named_logs(tmp_path: Path) -> None:
    """A training set needs one format: --formats mcap writes the MCAP files (byte-equal to an all-formats run's)
    and no ROS1 or rosbag2 folder."""
    assert (
        gen.main(
            [
                "--out",
                str(tmp_path / "mcap_only"),
                "--episodes",
                "1",
                "--formats",
                "mcap",
                "--duration-scale",
                str(SCALE),
            ]
        )
        == 0
    )
    gen.generate(tmp_path / "all", episodes=1, duration_scale=SCALE)
    assert sorted(p.name for p in (tmp_path / "mcap_only").iterdir()) == ["ground_truth.json", "mcap"]
    ours = (tmp_path / "mcap_only" / "mcap" / "episode_000.mcap").read_bytes()
    assert ours == (tmp_path / "all" / "mcap" / "episode_000.mcap").read_bytes()
    gt_a = json.loads((tmp_path / "mcap_only" / "ground_truth.json").read_text())
    gt_b = json.loads((tmp_path / "all" / "ground_truth.json").read_text())
    assert gt_a == gt_b
    with pytest.raises(ValueError, match="formats must be a non-empty subset"):
        gen.generate(tmp_path / "bad", episodes=1, formats=["mp4"])
    with pytest.raises(SystemExit):
        gen.main(["--out", str(tmp_path / "bad2"), "--episodes", "1", "--formats", "ros3"])
