"""Multi-source features at the episode level: each source synchronised and staleness-checked on its own."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from bimanual_logs import TYPES, two_arm_messages

from prowam_data.export.episode import EpisodeError, read_episode
from prowam_data.mapping import parse_mapping
from prowam_data.readers import open_log
from prowam_data.readers.logwriter import write_log

BASE = """
[dataset]
fps = 10
[task]
source = "fixed"
text = "x"
[features."observation.state"]
sources = [
  { topic = "/left/joint_states", joints = ["left_panda_joint1", "left_panda_joint2"] },
  { topic = "/right/joint_states", joints = ["right_panda_joint1"] },
]
"""


def episode(tmp_path: Path, text: str, drop: tuple[str, float, float] | None = None):  # noqa: ANN201
    msgs = two_arm_messages()
    if drop is not None:  # a silence on one topic
        topic, a, b = drop
        t0 = msgs[0].t_ns
        msgs = [m for m in msgs if not (m.topic == topic and a <= (m.t_ns - t0) / 1e9 < b)]
    log = write_log(tmp_path / "two_arm.mcap", "mcap", TYPES, msgs)
    mapping = parse_mapping(tomllib.loads(text), tmp_path / "m.toml")
    with open_log(log) as reader:
        return read_episode(reader, mapping)


def test_action_from_per_arm_topics_and_names_in_source_order(tmp_path: Path) -> None:
    text = (
        BASE + '[features.action]\nsources = [{ topic = "/left/gripper_width" }, { topic = "/right/gripper_width" }]\n'
    )
    ep = episode(tmp_path, text)
    assert ep.names["observation.state"] == ["left_panda_joint1", "left_panda_joint2", "right_panda_joint1"]
    assert ep.names["action"] == ["action_0", "action_1"]
    assert ep.numeric["action"].shape == (ep.num_frames, 2)
    assert ep.action_source == "topic /left/gripper_width, /right/gripper_width"
    k = np.flatnonzero(np.isclose(ep.numeric["action"][:, 0], 0.0))  # left gripper closed at 1.0 .. 2.0 s
    assert (k.min(), k.max()) == (10, 19)
    assert set(ep.report.samples) == {"observation.state[0]", "observation.state[1]", "action[0]", "action[1]"}


def test_a_stale_source_drops_its_frames_under_its_own_name(tmp_path: Path) -> None:
    text = BASE + "[sync]\nmax_staleness_s = 0.05\n"  # hold: a frame is stale 50 ms after its sample
    full = episode(tmp_path, text)
    ep = episode(tmp_path, text, drop=("/right/joint_states", 1.0, 1.5))
    assert ep.num_frames == full.num_frames - 4  # 1.1 .. 1.4 s (1.0 s holds the sample of 0.98 s)
    assert list(ep.report.dropped) == ["stale observation.state[1] (/right/joint_states, > 0.05 s)"]
    assert ep.report.worst_staleness_s["observation.state[0]"] == 0.0


def test_sources_must_not_repeat_names(tmp_path: Path) -> None:
    text = BASE.replace(
        'joints = ["right_panda_joint1"]', 'joints = ["right_panda_joint1"], names = ["left_panda_joint2"]'
    )
    with pytest.raises(
        EpisodeError, match=r"observation.state: its sources give the value name left_panda_joint2 more"
    ):
        episode(tmp_path, text)
