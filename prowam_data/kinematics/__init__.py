"""Kinematics layer: robot registry over example-robot-data and batched end-effector FK."""

from __future__ import annotations

from prowam_data.kinematics.fk import base_pose, ee_placements, ee_positions, ee_speeds
from prowam_data.kinematics.robots import (
    ROBOTS,
    KinematicsError,
    Robot,
    RobotSpec,
    find_robots_dir,
    load_robot,
    robot_names,
)

__all__ = [
    "ROBOTS",
    "KinematicsError",
    "Robot",
    "RobotSpec",
    "base_pose",
    "ee_placements",
    "ee_positions",
    "ee_speeds",
    "find_robots_dir",
    "load_robot",
    "robot_names",
]
