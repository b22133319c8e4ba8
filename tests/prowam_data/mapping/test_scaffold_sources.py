"""``--scaffold`` on per-arm bags (one source per arm) and on HDF5 files: the scaffold ingests as it is."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from bimanual_logs import TYPES, two_arm_messages
from hdf5_episodes import write_act, write_robomimic

from prowam_cli.main import main
from prowam_data.mapping import parse_mapping
from prowam_data.readers.logwriter import write_log


def scaffold(log: Path, capsys: pytest.CaptureFixture[str]) -> str:
    assert main(["ingest", "--scaffold", str(log)]) == 0
    return capsys.readouterr().out


def ingest_scaffold(log: Path, text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    mapping = tmp_path / "scaffold.toml"
    mapping.write_text(text)
    out = tmp_path / "ds"
    rc = main(["ingest", str(log), "--mapping", str(mapping), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    return out


def test_per_arm_topics_get_one_source_each(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_log(tmp_path / "logs" / "two_arm.mcap", "mcap", TYPES, two_arm_messages())
    text = scaffold(log, capsys)
    m = parse_mapping(tomllib.loads(text), Path("scaffold.toml"))
    state, gripper = m.feature("observation.state"), m.feature("observation.gripper")
    assert state is not None and [p.topic for p in state.parts] == ["/left/joint_states", "/right/joint_states"]
    assert state.parts[0].joints[0] == "left_panda_joint1" and len(state.parts[1].joints) == 7
    assert gripper is not None and [p.topic for p in gripper.parts] == ["/left/gripper_width", "/right/gripper_width"]
    assert m.robot.arms == 2 and m.feature("action").derive == "next_state"
    out = ingest_scaffold(log, text, tmp_path, capsys)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["shape"] == [14]
    assert info["features"]["observation.gripper"]["names"] == ["gripper_0", "gripper_1"]


@pytest.mark.parametrize("layout", ["act", "act-jpeg", "robomimic"])
def test_hdf5_scaffold_ingests_as_it_is(tmp_path: Path, layout: str, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "in" / "episode_0.hdf5"
    if layout == "robomimic":
        write_robomimic(src, lengths=(5, 6), train=(0,))
    else:
        write_act(src, steps=6, compress=layout == "act-jpeg")
    text = scaffold(src, capsys)
    m = parse_mapping(tomllib.loads(text), Path("scaffold.toml"))
    assert m.feature("observation.state") is not None and m.feature("action") is not None
    cams = [f for f in m.features if f.is_image]
    assert len(cams) == 2  # robomimic: agentview and eye_in_hand; ACT: left_wrist and top
    assert all(f.flip == ("vertical" if layout == "robomimic" else "") for f in cams)
    out = ingest_scaffold(src, text, tmp_path, capsys)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == (2 if layout == "robomimic" else 1)
    assert info["fps"] == (20 if layout == "robomimic" else 50)
    if layout == "robomimic":
        tasks = (out / "meta" / "tasks.parquet").read_bytes()
        assert b"put the black bowl on the plate" in tasks


def test_inspect_hdf5(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "demo.hdf5"
    write_robomimic(src, lengths=(5, 6, 7), train=(0,))
    assert main(["inspect", str(src), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["format"] == "hdf5-robomimic" and summary["metadata"]["demos"] == "3"
    names = {t["name"]: t for t in summary["topics"]}
    assert names["actions"]["count"] == 5 and names["actions"]["rate_hz"] == pytest.approx(20)
    assert main(["inspect", str(src)]) == 0
    assert "obs/agentview_rgb" in capsys.readouterr().out
