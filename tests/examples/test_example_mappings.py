"""The mappings under examples/ load, and the HDF5 ones ingest files of their layout as they stand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hdf5_episodes import write_act, write_robomimic

from prowam_cli.main import main
from prowam_data.labels.config import load_label_config
from prowam_data.mapping import load_mapping

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.mark.parametrize("name", ["aloha_act", "bimanual", "robomimic_libero", "split_demos"])
def test_example_mapping_loads(name: str) -> None:
    m = load_mapping(EXAMPLES / f"{name}.toml")
    assert m.features


def test_bimanual_example_pairs_with_its_label_config() -> None:
    m = load_mapping(EXAMPLES / "bimanual.toml")
    cfg = load_label_config(EXAMPLES / "bimanual_labels.toml")
    state = m.feature("observation.state")
    assert state is not None and len(cfg.arms) == len(state.parts) == m.robot.arms == 2
    for arm, part in zip(cfg.arms, state.parts, strict=True):
        assert arm.joints == part.joints


@pytest.mark.parametrize("name", ["aloha_act", "robomimic_libero"])
def test_hdf5_example_ingests(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if name == "aloha_act":
        write_act(tmp_path / "in" / "episode_0.hdf5", steps=6, compress=True)
    else:
        write_robomimic(tmp_path / "in" / "libero_demo.hdf5", lengths=(5, 6, 4), train=(1, 2))
    out = tmp_path / "ds"
    rc = main(["ingest", str(tmp_path / "in"), "--mapping", str(EXAMPLES / f"{name}.toml"), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == (1 if name == "aloha_act" else 2)
    if name == "aloha_act":
        assert info["features"]["observation.state"]["names"][7] == "right_waist"
        assert info["features"]["observation.gripper"]["names"] == ["left_gripper", "right_gripper"]
