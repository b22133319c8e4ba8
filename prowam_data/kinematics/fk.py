"""Batched forward kinematics of whole episodes and end-effector speeds.

Per configuration this runs ``pin.forwardKinematics`` then ``pin.updateFramePlacement`` of the one
end-effector frame, which measured about 1.5x faster than ``pin.framesForwardKinematics`` (that
updates every frame) on the Panda; see ``bench/bench_fk.py``. One ``pin.Data`` serves one worker:
pass your own per thread, or let each call create one. Never share a ``Data`` across threads.

Rows of ``q`` with a NaN (or inf) are not given to Pinocchio; their output rows are NaN so the caller
can mark those frames invalid.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from prowam_data.kinematics.robots import KinematicsError, Robot

logger = logging.getLogger(__name__)


def base_pose(xyz: Sequence[float], rpy: Sequence[float]) -> pin.SE3:
    """World pose of the robot base from a translation (m) and roll-pitch-yaw angles (rad, ZYX)."""
    xyz_a = np.asarray(xyz, dtype=np.float64)
    rpy_a = np.asarray(rpy, dtype=np.float64)
    if xyz_a.shape != (3,) or rpy_a.shape != (3,) or not (np.isfinite(xyz_a).all() and np.isfinite(rpy_a).all()):
        raise KinematicsError(f"base pose: expected 3 finite xyz and 3 finite rpy values, got xyz={xyz} rpy={rpy}")
    return pin.SE3(pin.rpy.rpyToMatrix(rpy_a), xyz_a)


def _check_q(robot: Robot, q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != robot.model.nq:
        raise KinematicsError(f"robot {robot.name!r}: q must have shape (T, nq={robot.model.nq}), got {q.shape}")
    return q


def _check_data(robot: Robot, data: pin.Data | None) -> pin.Data:
    if data is None:
        return robot.model.createData()
    if len(data.oMi) != robot.model.njoints or len(data.oMf) != robot.model.nframes:
        raise KinematicsError(f"robot {robot.name!r}: data was not created from this robot's model")
    return data


def _ee_loop(robot: Robot, q: np.ndarray, data: pin.Data, rotations: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """FK of the valid rows; returns positions (T, 3) and, if asked, rotations (T, 3, 3), NaN elsewhere."""
    T = q.shape[0]
    pos = np.full((T, 3), np.nan)
    rot = np.full((T, 3, 3), np.nan) if rotations else None
    valid = np.isfinite(q).all(axis=1)
    if not valid.all():
        logger.debug("robot %r: %d of %d configurations are not finite", robot.name, int((~valid).sum()), T)
    model, fid = robot.model, robot.ee_frame_id
    forward_kinematics, update_frame_placement = pin.forwardKinematics, pin.updateFramePlacement
    for i in np.flatnonzero(valid).tolist():
        # joint placements, then the placement of the one end-effector frame
        forward_kinematics(model, data, q[i])
        oMf_ee = update_frame_placement(model, data, fid)
        pos[i] = oMf_ee.translation
        if rot is not None:
            rot[i] = oMf_ee.rotation
    return pos, rot


def _apply_base(base: pin.SE3, pos: np.ndarray, rot: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """``oMf_ee = base * oMf_ee`` for every row, vectorized (NaN rows stay NaN)."""
    R, p = np.asarray(base.rotation), np.asarray(base.translation)
    pos = pos @ R.T + p
    if rot is not None:
        rot = np.einsum("ij,tjk->tik", R, rot)
    return pos, rot


def ee_positions(robot: Robot, q: np.ndarray, base: pin.SE3 | None = None, data: pin.Data | None = None) -> np.ndarray:
    """World positions (T, 3) of ``robot.ee_frame`` for configurations ``q`` (T, nq).

    ``base`` is the pose of the robot's root in the world (identity if None). Non-finite rows of
    ``q`` give NaN rows.
    """
    q = _check_q(robot, q)
    data = _check_data(robot, data)
    pos, _ = _ee_loop(robot, q, data, rotations=False)
    if base is not None:
        pos, _ = _apply_base(base, pos, None)
    return pos


def ee_placements(robot: Robot, q: np.ndarray, base: pin.SE3 | None = None, data: pin.Data | None = None) -> np.ndarray:
    """World placements of ``robot.ee_frame`` as homogeneous matrices (T, 4, 4); NaN for non-finite rows."""
    q = _check_q(robot, q)
    data = _check_data(robot, data)
    pos, rot = _ee_loop(robot, q, data, rotations=True)
    assert rot is not None
    if base is not None:
        pos, rot = _apply_base(base, pos, rot)
    oMf_ee = np.zeros((q.shape[0], 4, 4))
    oMf_ee[:, :3, :3] = rot
    oMf_ee[:, :3, 3] = pos
    oMf_ee[:, 3, 3] = 1.0
    return oMf_ee


def ee_speeds(pos: np.ndarray, fps: float) -> np.ndarray:
    """End-effector speed (T,) in m/s from positions (T, 3) sampled at ``fps``.

    Central differences inside, one-sided at the ends; T == 1 gives 0. A NaN position gives a NaN
    speed at that frame and at the frames whose difference uses it.
    """
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise KinematicsError(f"ee speeds: positions must have shape (T, 3), got {pos.shape}")
    if not (np.isfinite(fps) and fps > 0):
        raise KinematicsError(f"ee speeds: fps must be a positive number, got {fps}")
    if pos.shape[0] < 2:
        return np.zeros(pos.shape[0])
    # velocity by finite differences, then its norm
    vel = np.gradient(pos, 1.0 / fps, axis=0)
    speeds = np.linalg.norm(vel, axis=1)
    # a central difference skips its own frame: mark frames without a position explicitly
    speeds[np.isnan(pos).any(axis=1)] = np.nan
    return speeds
