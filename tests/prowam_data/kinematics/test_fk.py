"""Batched FK: Panda against Franka's published DH table, base pose, NaN rows, speeds, determinism."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from prowam_data.kinematics import (
    KinematicsError,
    Robot,
    base_pose,
    ee_placements,
    ee_positions,
    ee_speeds,
    load_robot,
)


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


def random_q(robot: Robot, n: int, seed: int) -> np.ndarray:
    """Uniform configurations within the joint limits."""
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.model.lowerPositionLimit, robot.model.upperPositionLimit, (n, robot.nq))


# Franka's published kinematics (Craig's modified DH): frame i from frame i-1 is
# RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i).
DH_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]
DH_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0]
DH_ALPHA = [0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2]
FLANGE_D = 0.107  # panda_link8
HAND_YAW = -np.pi / 4  # panda_hand about the flange z axis
TCP_Z = 0.1034  # panda_hand_tcp along the hand z axis


def craig_dh(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def franka_tcp(q_arm: np.ndarray) -> np.ndarray:
    """Independent TCP pose (4x4) of the Panda from the DH table, flange and hand offsets."""
    T = np.eye(4)
    for a, d, alpha, theta in zip(DH_A, DH_D, DH_ALPHA, q_arm, strict=True):
        T = T @ craig_dh(a, d, alpha, theta)
    T = T @ craig_dh(0.0, FLANGE_D, 0.0, 0.0)
    hand = craig_dh(0.0, TCP_Z, 0.0, HAND_YAW)  # RotZ(-pi/4) then 0.1034 m along z
    return T @ hand


def test_panda_tcp_matches_franka_dh(panda: Robot) -> None:
    q = random_q(panda, 1000, seed=0)
    oMf_ee = ee_placements(panda, q)
    reference = np.array([franka_tcp(row[:7]) for row in q])
    # positions within 1 mm; the URDF and the DH table use the same frame conventions, so the
    # rotations agree directly (no re-orientation of either side is needed)
    pos_err = np.linalg.norm(oMf_ee[:, :3, 3] - reference[:, :3, 3], axis=1)
    assert pos_err.max() < 1e-3, pos_err.max()
    rot_err = [np.linalg.norm(pin.log3(a[:3, :3].T @ b[:3, :3])) for a, b in zip(oMf_ee, reference, strict=True)]
    assert max(rot_err) < 1e-3, max(rot_err)
    np.testing.assert_allclose(ee_positions(panda, q), oMf_ee[:, :3, 3], atol=0, rtol=0)


def test_matches_frames_forward_kinematics(panda: Robot) -> None:
    q = random_q(panda, 50, seed=1)
    data = panda.model.createData()
    expected = []
    for row in q:
        pin.framesForwardKinematics(panda.model, data, row)
        expected.append(data.oMf[panda.ee_frame_id].translation.copy())
    np.testing.assert_allclose(ee_positions(panda, q, data=data), np.array(expected), atol=1e-12)


def test_base_pose_is_left_multiplied(panda: Robot) -> None:
    q = random_q(panda, 20, seed=2)
    base = base_pose([0.3, -0.2, 0.75], [0.1, -0.2, 1.2])
    np.testing.assert_allclose(base.rotation, pin.rpy.rpyToMatrix(0.1, -0.2, 1.2))
    world = ee_placements(panda, q, base=base)
    local = ee_placements(panda, q)
    for oMf_ee, bMf_ee in zip(world, local, strict=True):
        np.testing.assert_allclose(oMf_ee, base.homogeneous @ bMf_ee, atol=1e-12)
    np.testing.assert_allclose(ee_positions(panda, q, base=base), world[:, :3, 3], atol=1e-12)
    # identity base changes nothing
    np.testing.assert_allclose(ee_positions(panda, q, base=pin.SE3.Identity()), local[:, :3, 3], atol=1e-15)


def test_base_pose_rejects_bad_input() -> None:
    with pytest.raises(KinematicsError, match="xyz"):
        base_pose([0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(KinematicsError, match="finite"):
        base_pose([0.0, 0.0, np.nan], [0.0, 0.0, 0.0])


def test_nan_rows_give_nan_positions(panda: Robot) -> None:
    q = random_q(panda, 10, seed=3)
    q[[2, 7], 3] = np.nan
    q[5, 0] = np.inf
    pos = ee_positions(panda, q, base=base_pose([1, 2, 3], [0, 0, 1]))
    bad = np.zeros(10, dtype=bool)
    bad[[2, 5, 7]] = True
    assert np.isnan(pos[bad]).all()
    assert np.isfinite(pos[~bad]).all()
    assert np.isnan(ee_placements(panda, q)[bad, :3]).all()


def test_bad_q_shape_and_foreign_data(panda: Robot) -> None:
    with pytest.raises(KinematicsError, match=r"nq=9"):
        ee_positions(panda, np.zeros((4, 7)))
    with pytest.raises(KinematicsError, match="model"):
        ee_positions(panda, np.zeros((1, 9)), data=load_robot("ur5").model.createData())


def test_empty_episode(panda: Robot) -> None:
    assert ee_positions(panda, np.zeros((0, 9))).shape == (0, 3)
    assert ee_speeds(np.zeros((0, 3)), 10.0).shape == (0,)


def test_speeds_of_a_straight_line() -> None:
    fps, v = 30.0, np.array([0.3, -0.4, 1.2])
    t = np.arange(50) / fps
    pos = np.array([0.1, 0.2, 0.3]) + t[:, None] * v
    np.testing.assert_allclose(ee_speeds(pos, fps), np.linalg.norm(v), rtol=1e-9)
    np.testing.assert_allclose(ee_speeds(pos[:2], fps), np.linalg.norm(v), rtol=1e-9)
    assert ee_speeds(pos[:1], fps).tolist() == [0.0]


def test_speeds_propagate_nan_and_check_input() -> None:
    pos = np.arange(30.0).reshape(10, 3)
    pos[4] = np.nan
    speeds = ee_speeds(pos, 10.0)
    assert np.isnan(speeds[[3, 4, 5]]).all() and np.isfinite(speeds[[0, 1, 2, 6, 7, 8, 9]]).all()
    with pytest.raises(KinematicsError, match="fps"):
        ee_speeds(pos, 0.0)
    with pytest.raises(KinematicsError, match=r"\(T, 3\)"):
        ee_speeds(np.zeros((5, 2)), 10.0)


def test_deterministic(panda: Robot) -> None:
    q = random_q(panda, 200, seed=4)
    base = base_pose([0.1, 0.0, 0.5], [0.0, 0.3, 0.0])
    first = ee_positions(panda, q, base=base)
    again = ee_positions(panda, q.copy(), base=base, data=panda.model.createData())
    assert np.array_equal(first, again)
    assert np.array_equal(ee_positions(load_robot("panda"), q, base=base), first)
