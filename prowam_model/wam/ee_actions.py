"""End-effector action chunks: the WAM predicts end-effector targets, the policy turns them into joint targets.

Not in the paper (``wam.action_space = "ee"``; docs/architecture.md). A dataset's ``action`` holds
joint targets; to reach an object the WAM then has to learn the arm's inverse kinematics from one
sample per scene. With ``"ee"`` stage 2 trains on the same actions mapped through the robot's
forward kinematics (Pinocchio, the robot ``label-gates`` used):

    action (T, A) = [arm joint targets ..., other dims (gripper)]
        --FK of the arm joint targets--> [p (3), R[:, 0] (3), R[:, 1] (3), other dims]   (T, 9 + A_other)

and the state gets the end effector's position (FK of the measured joints). Online, each row of a
sampled chunk goes back to joint targets by damped least-squares inverse kinematics, warm-started
from the measured joints for the first row and from the previous row's solution after it; the
other dims pass through. The rotation is the first two columns of R (continuous, unlike Euler
angles), re-orthonormalised (Gram-Schmidt) before the inverse kinematics.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pinocchio as pin

from prowam_data.kinematics.fk import ee_placements, ee_positions
from prowam_data.kinematics.robots import KinematicsError, Robot, load_robot

ACTION_SPACES = ("joint", "ee")
GRIPPER_COLUMN = 9  # the first "other" dim of an end-effector action (after p and two rotation columns)


class EEActionSpace:
    """Joint-target actions <-> end-effector-target actions for one robot and one action layout."""

    def __init__(self, robot: Robot, action_names: Sequence[str], state_names: Sequence[str]) -> None:
        self.robot = robot
        self.action_names = [str(n) for n in action_names]
        self.state_names = [str(n) for n in state_names]
        self.action_index = robot.q_index(self.action_names)  # per model joint: its action column or -1
        self.state_index = robot.q_index(self.state_names)
        arm = set(robot.arm_joints)
        fed = [(n, int(c)) for n, c in zip(robot.joint_names, self.action_index, strict=True) if c >= 0 and n in arm]
        self.arm_cols = [c for _, c in fed]  # action columns of the arm joints
        self.arm_q = [int(robot.model.joints[robot.model.getJointId(n)].idx_q) for n, _ in fed]  # their q index
        if any(robot.model.joints[robot.model.getJointId(n)].nq != 1 for n in robot.joint_names if n in arm):
            raise KinematicsError(f"robot {robot.name!r}: ee actions need one q per arm joint (no continuous joints)")
        self.other_cols = [c for c in range(len(self.action_names)) if c not in self.arm_cols]
        self.data = robot.model.createData()  # one Data for this policy / loader

    @property
    def dim(self) -> int:
        return GRIPPER_COLUMN + len(self.other_cols)

    def to_dict(self) -> dict[str, Any]:
        return {
            "robot": self.robot.name,
            "urdf": str(self.robot.urdf_path),
            "root_body": self.robot.root_body,  # MJCF robots: "urdf" is the scene file
            "ee_frame": self.robot.ee_frame,
            "action_names": self.action_names,
            "state_names": self.state_names,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EEActionSpace:
        try:
            robot = load_robot(d["robot"], ee_frame=d["ee_frame"])
        except KinematicsError:  # not a registered name: the file recorded at training time
            if d.get("root_body"):
                robot = load_robot(d["robot"], mjcf=d["urdf"], root_body=d["root_body"], ee_frame=d["ee_frame"])
            else:
                robot = load_robot(d["robot"], urdf=d["urdf"], ee_frame=d["ee_frame"])
        return cls(robot, d["action_names"], d["state_names"])

    def to_ee(self, actions: np.ndarray) -> np.ndarray:
        """Joint-target actions (T, A) -> end-effector targets (T, 9 + A_other)."""
        a = np.asarray(actions, dtype=np.float64)
        q = self.robot.q_from_state(a, self.action_index)  # (T, nq)
        oMf_ee = ee_placements(self.robot, q, data=self.data)  # (T, 4, 4)
        rot2 = oMf_ee[:, :3, :2].transpose(0, 2, 1).reshape(len(a), 6)  # R[:, 0], R[:, 1]
        return np.concatenate([oMf_ee[:, :3, 3], rot2, a[:, self.other_cols]], axis=1).astype(np.float32)

    def ee_position(self, state: np.ndarray) -> np.ndarray:
        """The end effector's position (T, 3) for measured states (T, D_s)."""
        q = self.robot.q_from_state(np.asarray(state, dtype=np.float64), self.state_index)
        return ee_positions(self.robot, q, data=self.data).astype(np.float32)

    def to_joint(self, ee: np.ndarray, state: np.ndarray, iters: int = 30, damp: float = 1e-4) -> np.ndarray:
        """End-effector targets (k, 9 + A_other) -> joint-target actions (k, A) by inverse kinematics, from the
        measured state (D_s,)."""
        ee = np.asarray(ee, dtype=np.float64)
        q = self.robot.q_from_state(np.asarray(state, dtype=np.float64)[None], self.state_index)[0]
        out = np.zeros((len(ee), len(self.action_names)), dtype=np.float32)
        for i, row in enumerate(ee):
            q = self.solve(q, target_placement(row[:3], row[3:9]), iters, damp)
            out[i, self.arm_cols] = q[self.arm_q]
            out[i, self.other_cols] = row[9:]
        return out

    def solve(self, q: np.ndarray, oMdes: pin.SE3, iters: int, damp: float) -> np.ndarray:
        """Damped least-squares IK of the end-effector frame on the arm joints, within the joint limits."""
        model, data, fid = self.robot.model, self.data, self.robot.ee_frame_id
        q = q.copy()
        lower, upper = model.lowerPositionLimit, model.upperPositionLimit
        arm = np.asarray(self.arm_q)
        for _ in range(iters):
            pin.framesForwardKinematics(model, data, q)
            iMd = data.oMf[fid].actInv(oMdes)
            err = pin.log(iMd).vector  # (6,) in the frame's local coordinates
            if np.linalg.norm(err) < 1e-6:
                break
            J = pin.computeFrameJacobian(model, data, q, fid)  # local frame
            J = -pin.Jlog6(iMd.inverse()) @ J
            Ja = J[:, arm]  # (6, n_arm)
            v = -Ja.T @ np.linalg.solve(Ja @ Ja.T + damp * np.eye(6), err)
            q[arm] = np.clip(q[arm] + v, lower[arm], upper[arm])
        return q


def target_placement(p: np.ndarray, rot2: np.ndarray) -> pin.SE3:
    """SE3 from a position and the first two columns of a rotation (re-orthonormalised)."""
    a, b = np.asarray(rot2[:3], dtype=np.float64), np.asarray(rot2[3:6], dtype=np.float64)
    x = a / max(np.linalg.norm(a), 1e-9)
    b = b - x * float(x @ b)
    y = b / max(np.linalg.norm(b), 1e-9)
    return pin.SE3(np.column_stack([x, y, np.cross(x, y)]), np.asarray(p, dtype=np.float64))
