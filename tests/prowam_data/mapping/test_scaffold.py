"""``--scaffold`` writes a mapping that loads, and that ingests the sample as it stands."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

from prowam_cli.main import main
from prowam_data.mapping import parse_mapping
from prowam_data.mapping.scaffold import scaffold_mapping
from prowam_data.readers import open_log

REPO = Path(__file__).resolve().parents[3]
BAG = REPO / "sample_data" / "ros1" / "episode_000.bag"


def test_scaffold_of_sample_bag() -> None:
    with open_log(BAG) as reader:
        text = scaffold_mapping(reader)
    m = parse_mapping(tomllib.loads(text), Path("scaffold.toml"))
    assert m.fps == 15  # the camera rate
    assert m.task.source == "topic" and m.task.topic == "/instruction"
    state = m.feature("observation.state")
    assert state is not None and state.topic == "/joint_states" and len(state.joints) == 9
    assert m.feature("action").topic == "/joint_command"
    assert m.feature("observation.gripper").topic == "/gripper/command"
    assert [f.topic for f in m.features if f.is_image] == ["/camera/color/image_raw/compressed"]
    for line in ("/joint_states  sensor_msgs/msg/JointState  376 msgs  50.0 Hz",):
        assert line in text


def test_scaffolded_mapping_ingests(tmp_path: Path) -> None:
    with open_log(BAG) as reader:
        (tmp_path / "m.toml").write_text(scaffold_mapping(reader))
    shutil.copy(BAG, tmp_path / BAG.name)
    out = tmp_path / "ds"
    assert main(["ingest", str(tmp_path / BAG.name), "--mapping", str(tmp_path / "m.toml"), "--out", str(out)]) == 0
    assert (out / "meta" / "info.json").exists()
