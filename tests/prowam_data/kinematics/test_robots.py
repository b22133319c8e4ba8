"""Robot registry, URDF loading errors and the state-to-q mapping."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from prowam_data.kinematics import (
    ROBOTS,
    KinematicsError,
    Robot,
    ee_positions,
    find_robots_dir,
    load_robot,
    robot_names,
)
from prowam_data.kinematics import robots as robots_module

PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]

FLOATING_URDF = """<?xml version="1.0"?>
<robot name="floater">
  <link name="world"/>
  <link name="body"/>
  <joint name="float" type="floating"><parent link="world"/><child link="body"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_every_registered_robot_loads(name: str) -> None:
    robot = load_robot(name)
    spec = ROBOTS[name]
    assert robot.name == name and robot.ee_frame == spec.ee_frame
    assert robot.model.frames[robot.ee_frame_id].name == spec.ee_frame
    assert robot.urdf_path.is_file() and robot.urdf_path.as_posix().endswith(spec.mjcf.partition("/")[2] or spec.urdf)
    assert robot.urdf_sha256 == hashlib.sha256(robot.urdf_path.read_bytes()).hexdigest()
    assert len(robot.joint_names) == robot.model.njoints - 1
    assert set(spec.gripper_joints) <= set(robot.joint_names)
    assert robot.arm_joints
    pos = ee_positions(robot, robot.neutral()[None, :])
    assert pos.shape == (1, 3) and np.isfinite(pos).all()


def test_registry_contents() -> None:
    assert {"panda", "ur3", "ur5", "ur10", "kinova", "so100", "so101"} <= set(robot_names())
    assert robot_names() == tuple(sorted(robot_names()))
    assert find_robots_dir().name == "robots" and (find_robots_dir() / ROBOTS["panda"].urdf).is_file()


def test_panda_layout(panda: Robot) -> None:
    assert panda.joint_names == (*PANDA_ARM, "panda_finger_joint1", "panda_finger_joint2")
    assert panda.nq == 9 and panda.arm_joints == tuple(PANDA_ARM) and panda.continuous_joints == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        panda.ee_frame = "panda_link8"  # type: ignore[misc]


def test_frame_name_collision_prefers_the_link() -> None:
    # the SO-100 URDF has a link and a revolute joint both called "gripper"
    so100 = load_robot("so100")
    assert so100.model.frames[so100.ee_frame_id].type == pin.FrameType.BODY


def test_unknown_robot_lists_known_names() -> None:
    with pytest.raises(KinematicsError, match=r"unknown robot 'pandaa'.*'panda'.*'ur5'"):
        load_robot("pandaa")
    with pytest.raises(KinematicsError, match="name"):
        load_robot()


def test_missing_urdf(tmp_path: Path) -> None:
    missing = tmp_path / "nope.urdf"
    with pytest.raises(KinematicsError, match=r"nope\.urdf.*not found"):
        load_robot(urdf=missing, ee_frame="tool0")


def test_unknown_ee_frame_lists_frames(panda: Robot) -> None:
    with pytest.raises(KinematicsError, match=r"'hand_tcp'.*'panda_link0'.*more\)") as info:
        load_robot("panda", ee_frame="hand_tcp")
    assert "\n" not in str(info.value)


def test_user_urdf(panda: Robot, tmp_path: Path) -> None:
    robot = load_robot(urdf=str(panda.urdf_path), ee_frame="panda_link8")
    assert robot.name == "panda" and robot.ee_frame == "panda_link8"
    # an unregistered name needs an explicit frame; the registry supplies no gripper joints
    with pytest.raises(KinematicsError, match="ee_frame is required"):
        load_robot("my_arm", urdf=panda.urdf_path)
    mine = load_robot("my_arm", urdf=panda.urdf_path, ee_frame="panda_hand_tcp")
    assert mine.name == "my_arm" and mine.gripper_joints == ()
    q = np.random.default_rng(0).uniform(-1.0, 1.0, (5, 9))
    assert np.array_equal(ee_positions(mine, q), ee_positions(panda, q))


def test_bad_urdfs(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.urdf"
    garbage.write_text("this is not xml")
    with pytest.raises(KinematicsError, match="garbage.urdf"):
        load_robot(urdf=garbage, ee_frame="x")
    floating = tmp_path / "floater.urdf"
    floating.write_text(FLOATING_URDF)
    with pytest.raises(KinematicsError, match=r"joint 'float'.*expected 1-dof"):
        load_robot(urdf=floating, ee_frame="body")


def test_robots_dir_not_found(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(robots_module, "_candidate_robot_dirs", lambda: [tmp_path / "absent"])
    robots_module.find_robots_dir.cache_clear()
    try:
        with pytest.raises(KinematicsError, match="example-robot-data not found"):
            load_robot("panda")
    finally:
        robots_module.find_robots_dir.cache_clear()


def test_q_index_reordered_with_extra_columns(panda: Robot, caplog: pytest.LogCaptureFixture) -> None:
    state_names = ["time", *reversed(PANDA_ARM), "gripper_width"]
    with caplog.at_level(logging.INFO, logger="prowam_data.kinematics.robots"):
        index = panda.q_index(state_names)
    assert index.tolist() == [7, 6, 5, 4, 3, 2, 1, -1, -1]
    assert panda.missing_joints(index) == ("panda_finger_joint1", "panda_finger_joint2")
    assert "panda_finger_joint1" in caplog.text
    # the state values land on the right joints, the fingers at their neutral value
    state = np.arange(2 * len(state_names), dtype=float).reshape(2, -1)
    q = panda.q_from_state(state, index)
    assert q.shape == (2, 9)
    np.testing.assert_array_equal(q[:, :7], state[:, 7:0:-1])
    np.testing.assert_array_equal(q[:, 7:], 0.0)


def test_q_index_with_joint_map(panda: Robot) -> None:
    state_names = [f"joint{i}" for i in range(1, 8)] + ["finger_joint1", "finger_joint2"]
    joint_map = {s: f"panda_{s}" for s in state_names}
    assert panda.q_index(state_names, joint_map).tolist() == list(range(9))
    # the map wins over an exact name: column 1 is named like joint 1 but mapped to joint 2
    index = panda.q_index(["a", "panda_joint1"], {"a": "panda_joint1", "panda_joint1": "panda_joint2"})
    assert index[:2].tolist() == [0, 1]
    with pytest.raises(KinematicsError, match=r"'panda_joint9'.*not model joints"):
        panda.q_index(state_names, {"joint1": "panda_joint9"})
    with pytest.raises(KinematicsError, match="two state columns"):
        panda.q_index(["a", "b"], {"a": "panda_joint1", "b": "panda_joint1"})


def test_q_index_without_arm_joints_fails(panda: Robot) -> None:
    with pytest.raises(KinematicsError, match=r"none of the arm joints.*'panda_joint1'.*'joint_a'.*joint_map") as info:
        panda.q_index(["joint_a", "joint_b", "panda_finger_joint1"])
    assert "\n" not in str(info.value)
    with pytest.raises(KinematicsError, match="duplicate"):
        panda.q_index(["panda_joint1", "panda_joint1"])
    assert panda.q_index(["t", "t", *PANDA_ARM])[0] == 2  # duplicates that feed no joint are fine


def test_q_from_state_checks_and_nan(panda: Robot) -> None:
    index = panda.q_index(PANDA_ARM)
    state = np.zeros((3, 7))
    state[1, 2] = np.nan
    q = panda.q_from_state(state, index)
    assert np.isnan(q[1, 2]) and np.isnan(ee_positions(panda, q)[1]).all()
    with pytest.raises(KinematicsError, match="2-D"):
        panda.q_from_state(np.zeros(7), index)
    with pytest.raises(KinematicsError, match="column"):
        panda.q_from_state(np.zeros((3, 5)), index)
    with pytest.raises(KinematicsError, match="one entry per model joint"):
        panda.q_from_state(state, index[:3])


def test_continuous_joints_take_cos_sin() -> None:
    kinova = load_robot("kinova")
    assert kinova.nq == 9 and len(kinova.joint_names) == 6
    assert kinova.continuous_joints == ("j2s6s200_joint_1", "j2s6s200_joint_4", "j2s6s200_joint_6")
    index = kinova.q_index(list(kinova.joint_names))
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, (20, 6))
    q = kinova.q_from_state(angles, index)
    # joint 1 is continuous: q[0:2] = (cos, sin); joint 2 is revolute: q[2] = angle
    np.testing.assert_allclose(q[:, 0:2], np.c_[np.cos(angles[:, 0]), np.sin(angles[:, 0])])
    np.testing.assert_allclose(q[:, 2], angles[:, 1])
    # a full turn of a continuous joint changes nothing; the FK agrees with Pinocchio's own mapping
    turned = angles.copy()
    turned[:, [0, 3, 5]] += 2 * np.pi
    np.testing.assert_allclose(ee_positions(kinova, kinova.q_from_state(turned, index)), ee_positions(kinova, q))
    # Pinocchio's own angle-to-q map: integrate the angles (nv == 6) from the neutral configuration
    q_ref = np.array([pin.integrate(kinova.model, pin.neutral(kinova.model), row) for row in angles])
    np.testing.assert_allclose(q, q_ref, atol=1e-12)
