"""MJCF robots: the robot's subtree of a MuJoCo scene, forward kinematics equal to MuJoCo's own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from prowam_data.kinematics import KinematicsError, Robot, ee_positions, load_robot

mujoco = pytest.importorskip("mujoco")

# A scene as simulators write them: a table, a mocap target welded to the hand, an object on a free
# joint, and the robot under a rotated joint-free mount; its hand is a rotated body without joints
# (Pinocchio merges it into the wrist joint) carrying the TCP site; two slide fingers.
SCENE = """<mujoco model="scene">
  <compiler angle="degree"/>
  <default><joint damping="1"/><default class="finger"><joint type="slide" range="0 0.04"/></default></default>
  <worldbody>
    <body name="table" pos="0 0 -0.1"><geom type="box" size="1 1 0.1"/></body>
    <body name="mocap" mocap="true" pos="0.5 0 0.5"><geom type="sphere" size="0.01" contype="0" conaffinity="0"/></body>
    <body name="mount" pos="0.1 -0.2 0.3" euler="0 0 30">
      <body name="base" pos="0 0 0.05" quat="0.9659258 0 0.258819 0">
        <geom type="cylinder" size="0.05 0.05"/>
        <body name="link1" pos="0 0 0.1">
          <joint name="j1" type="hinge" axis="0 0 1" range="-170 170"/>
          <geom type="capsule" size="0.03" fromto="0 0 0 0 0 0.3"/>
          <body name="link2" pos="0 0 0.3" euler="90 0 0">
            <joint name="j2" type="hinge" axis="0 0 1" range="-120 120"/>
            <geom type="capsule" size="0.03" fromto="0 0 0 0.3 0 0"/>
            <body name="hand" pos="0.3 0 0" euler="0 90 45">
              <geom type="box" size="0.02 0.04 0.02"/>
              <site name="tcp" pos="0.01 0.02 0.1" quat="0.7071068 0.7071068 0 0"/>
              <body name="finger_l" pos="0 0.02 0.05">
                <joint name="fl" class="finger" axis="0 1 0"/>
                <geom type="box" size="0.005 0.005 0.02"/>
              </body>
              <body name="finger_r" pos="0 -0.02 0.05">
                <joint name="fr" class="finger" axis="0 -1 0"/>
                <geom type="box" size="0.005 0.005 0.02"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="cube" pos="0.4 0.1 0.02"><freejoint name="cube_free"/><geom type="box" size="0.02 0.02 0.02"/></body>
  </worldbody>
  <equality><weld body1="mocap" body2="hand"/></equality>
  <actuator><position joint="fl"/><position joint="fr"/></actuator>
</mujoco>
"""


@pytest.fixture
def scene(tmp_path: Path) -> Path:
    path = tmp_path / "scene.xml"
    path.write_text(SCENE)
    return path


def _mujoco_poses(m, q_by_joint: dict[str, float]):  # noqa: ANN001, ANN202
    d = mujoco.MjData(m)
    for name, value in q_by_joint.items():
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = value
    mujoco.mj_kinematics(m, d)
    return d


def _assert_fk_equals_mujoco(robot: Robot, scene_path: Path, frames: list[tuple[str, str]], draws: int) -> None:
    """For random joint values: every (kind, name) frame's position and rotation equal MuJoCo's."""
    m = mujoco.MjModel.from_xml_path(str(scene_path))
    data = robot.model.createData()
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(draws):
        q = {}
        for name in robot.joint_names:
            lo, hi = m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]
            q[name] = rng.uniform(lo, hi) if hi > lo else rng.uniform(-2.0, 2.0)
        d = _mujoco_poses(m, q)
        pin.framesForwardKinematics(robot.model, data, np.array([q[n] for n in robot.joint_names]))
        for kind, name in frames:
            oMf = data.oMf[robot.model.getFrameId(name)]
            if kind == "site":
                sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
                pos, rot = d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3)
            else:
                bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
                pos, rot = d.xpos[bid], d.xmat[bid].reshape(3, 3)
            worst = max(worst, float(np.abs(oMf.translation - pos).max()), float(np.abs(oMf.rotation - rot).max()))
    assert worst < 1e-9, worst


def test_the_robots_subtree_has_mujocos_forward_kinematics(scene: Path) -> None:
    robot = load_robot(mjcf=scene, root_body="base", ee_frame="tcp")
    assert robot.name == "scene" and robot.root_body == "base" and robot.urdf_path == scene.resolve()
    assert robot.joint_names == ("j1", "j2", "fl", "fr")  # no cube, no mocap, no table
    frames = [("site", "tcp"), ("body", "hand"), ("body", "link2"), ("body", "finger_l"), ("body", "base")]
    _assert_fk_equals_mujoco(robot, scene, frames, draws=25)
    # the batched FK of the labels reads the same site
    m = mujoco.MjModel.from_xml_path(str(scene))
    d = _mujoco_poses(m, {"j1": 0.3, "j2": -0.7, "fl": 0.01, "fr": 0.02})
    pos = ee_positions(robot, np.array([[0.3, -0.7, 0.01, 0.02]]))
    np.testing.assert_allclose(pos[0], d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")], atol=1e-9)


def test_bad_mjcf_inputs_name_the_file_and_the_problem(scene: Path, tmp_path: Path) -> None:
    with pytest.raises(KinematicsError, match=r"no body 'arm' in the scene; its bodies are \['table', 'mocap'"):
        load_robot(mjcf=scene, root_body="arm", ee_frame="tcp")
    with pytest.raises(KinematicsError, match=r"root body 'hand' hangs below body 'link2', which has joints"):
        load_robot(mjcf=scene, root_body="hand", ee_frame="tcp")
    with pytest.raises(KinematicsError, match=r"MJCF .*scene\.xml\): root_body is required"):
        load_robot(mjcf=scene, ee_frame="tcp")
    with pytest.raises(KinematicsError, match=r"no frame 'gripper' in the model"):
        load_robot(mjcf=scene, root_body="base", ee_frame="gripper")
    with pytest.raises(KinematicsError, match="not both"):
        load_robot(urdf=scene, mjcf=scene, root_body="base", ee_frame="tcp")
    garbage = tmp_path / "garbage.xml"
    garbage.write_text("<mujoco><worldbody><body name='x'><joint type='nonsense'/></body></worldbody></mujoco>")
    with pytest.raises(KinematicsError, match=r"garbage\.xml.*MuJoCo could not compile it"):
        load_robot(mjcf=garbage, root_body="x", ee_frame="x")
    with pytest.raises(KinematicsError, match=r"absent\.xml\): MJCF file not found"):
        load_robot(mjcf=tmp_path / "absent.xml", root_body="base", ee_frame="tcp")


def test_metaworld_sawyer_matches_the_simulator(tmp_path: Path) -> None:
    """The registry's Meta-World Sawyer: 7 arm joints and 2 fingers, FK equal to MuJoCo's on its own scene."""
    pytest.importorskip("metaworld")
    robot = load_robot("metaworld_sawyer")
    assert robot.joint_names == (*(f"right_j{i}" for i in range(7)), "r_close", "l_close")
    assert robot.gripper_joints == ("r_close", "l_close") and len(robot.arm_joints) == 7
    frames = [("site", "endEffector"), ("body", "hand"), ("body", "rightpad"), ("body", "leftpad")]
    _assert_fk_equals_mujoco(robot, robot.urdf_path, frames, draws=10)
