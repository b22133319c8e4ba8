"""A two-arm log (one JointState and one gripper-width topic per arm, different bases) ingests into
one two-arm state, and label-gates labels both arms: FK checked against plain Pinocchio."""

from __future__ import annotations

import json
from importlib.metadata import distribution
from pathlib import Path

import numpy as np
import pinocchio as pin
import pyarrow.parquet as pq
import pytest
from bimanual_logs import ARM_JOINTS, ARMS, SECONDS, TYPES, q_of, two_arm_messages

from prowam_cli.main import main
from prowam_data.readers.logwriter import write_log

FPS = 10

MAPPING = """
[dataset]
fps = 10
[task]
source = "fixed"
text = "hand the cube over"
[robot]
name = "panda"
arms = 2
[features."observation.state"]
sources = [
  { topic = "/left/joint_states", joints = [LEFT] },
  { topic = "/right/joint_states", joints = [RIGHT] },
]
interpolation = "linear"
[features."observation.gripper"]
sources = [
  { topic = "/left/gripper_width", names = ["left_width"] },
  { topic = "/right/gripper_width", names = ["right_width"] },
]
[features.action]
derive = "next_state"
"""


def label_config(path: Path) -> Path:
    lines = ['[robot]\nname = "panda"\nstate_key = "observation.state"\ngripper_key = "observation.gripper"\n']
    lines.append('[gates]\ngripper_closed = "low"\n')
    for i, (arm, (xyz, rpy, _)) in enumerate(ARMS.items()):
        joints = ", ".join(f'"{arm}_{j}"' for j in ARM_JOINTS)
        lines.append(
            f"[[arm]]\njoints = [{joints}]\nbase_xyz = {list(xyz)}\nbase_rpy = {list(rpy)}\ngripper_index = {i}\n"
        )
    path.write_text("\n".join(lines))
    return path


def panda_urdf() -> Path:
    """example-robot-data's panda.urdf, found through the distribution's own file list."""
    files = distribution("example-robot-data").files or []
    return Path(next(f for f in files if str(f).endswith("panda_description/urdf/panda.urdf")).locate())


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the URDF convention, written out."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@pytest.fixture
def two_arm_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    log = write_log(tmp_path / "logs" / "two_arm.mcap", "mcap", TYPES, two_arm_messages())
    left = ", ".join(f'"left_{j}"' for j in ARM_JOINTS)
    right = ", ".join(f'"right_{j}"' for j in ARM_JOINTS)
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(MAPPING.replace("LEFT", left).replace("RIGHT", right))
    out = tmp_path / "ds"
    assert main(["ingest", str(log), "--mapping", str(mapping), "--out", str(out)]) == 0, capsys.readouterr().err
    return out


def test_two_arm_log_ingests_and_labels_both_arms(two_arm_dataset: Path, tmp_path: Path) -> None:
    ds = two_arm_dataset
    info = json.loads((ds / "meta" / "info.json").read_text())
    state_names = info["features"]["observation.state"]["names"]
    assert state_names == [f"left_{j}" for j in ARM_JOINTS] + [f"right_{j}" for j in ARM_JOINTS]
    assert info["features"]["observation.gripper"]["names"] == ["left_width", "right_width"]
    meta = json.loads((ds / "meta" / "prowam.json").read_text())
    sync = meta["ingest"]["episodes"][0]["sync"]
    # each source was synchronised on its own
    assert set(sync["samples"]) >= {"observation.state[0]", "observation.state[1]", "observation.gripper[1]"}
    frames = pq.read_table(sorted((ds / "data").rglob("*.parquet"))[0]).to_pydict()
    state = np.array(frames["observation.state"])
    assert state.shape == (round(SECONDS * FPS) + 1, 14)  # 0 .. 3.6 s
    t_s = np.arange(len(state)) / FPS  # the grid falls on samples: the state is the logged one
    np.testing.assert_allclose(state[:, :7], np.stack([q_of("left", t) for t in t_s]), atol=1e-6)
    np.testing.assert_allclose(state[:, 7:], np.stack([q_of("right", t) for t in t_s]), atol=1e-6)

    assert main(["label-gates", str(ds), "--config", str(label_config(tmp_path / "labels.toml"))]) == 0
    labeled = pq.read_table(sorted((ds / "data").rglob("*.parquet"))[0]).to_pydict()
    ee_pos = np.array(labeled["prowam.ee_pos"]).reshape(-1, 2, 3)  # (T, arm, xyz)

    # FK in the test: plain Pinocchio on the URDF, base transform applied here
    model = pin.buildModelFromUrdf(str(panda_urdf()))
    data = model.createData()
    tcp = model.getFrameId("panda_hand_tcp")
    idx_q = [model.joints[model.getJointId(j)].idx_q for j in ARM_JOINTS]
    for a, (xyz, rpy, _) in enumerate(ARMS.values()):
        rot, trans = rpy_matrix(*rpy), np.array(xyz)
        for k in range(len(state)):
            q = pin.neutral(model)
            q[idx_q] = state[k, 7 * a : 7 * a + 7]
            pin.framesForwardKinematics(model, data, q)
            want = rot @ data.oMf[tcp].translation + trans
            assert np.max(np.abs(ee_pos[k, a] - want)) < 1e-6, (a, k, ee_pos[k, a], want)
    assert np.max(np.abs(ee_pos[:, 0] - ee_pos[:, 1])) > 0.3  # two different arms, not one twice

    anchors = np.flatnonzero(np.array(labeled["prowam.anchor_gripper"]).reshape(-1))
    want_frames = [round(t * FPS) for arm in ARMS.values() for t in arm[2]]  # 10, 20 (left), 16, 26 (right)
    for f in want_frames:
        assert np.min(np.abs(anchors - f)) <= 1, (f, anchors)
    assert len(anchors) == 4, anchors
