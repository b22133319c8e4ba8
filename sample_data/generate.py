"""Deterministic sample-data generator for prowam.

A scripted Franka Panda picks a coloured cube and places it on a coloured plate. The TCP
(``panda_hand_tcp``) follows minimum-jerk Cartesian segments between waypoints, the arm joint
trajectory comes from Pinocchio CLIK (damped least squares, warm-started), and a plain OpenCV
pinhole renderer draws a 128x128 RGB camera stream. Every episode is written with identical
messages as a ROS1 bag, a ROS2 sqlite3 bag and a standalone ROS2 MCAP file, plus a
``ground_truth.json`` describing the scene, the gripper events and the task stages.

Usage::

    python sample_data/generate.py [--out sample_data] [--episodes 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pinocchio as pin

from prowam_data.kinematics import ROBOTS, load_robot
from prowam_data.logwriter import LogMessage, f64_array, header, write_log

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

ROBOT_NAME = "panda"
URDF_RELPATH = ROBOTS[ROBOT_NAME].urdf  # inside example-robot-data/robots
EE_FRAME = "panda_hand_tcp"
ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
FINGER_JOINTS = ["panda_finger_joint1", "panda_finger_joint2"]
JOINT_NAMES = ARM_JOINTS + FINGER_JOINTS
Q_READY = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])

EPOCH_BASE_NS = 1_700_000_000 * 10**9
EPISODE_SPACING_NS = 3600 * 10**9  # one hour between episode starts
TICK_NS = 10_000_000  # 100 Hz control / joint-state clock
GRIPPER_PERIOD_NS = 100_000_000  # 10 Hz
CAMERA_RATE_HZ = 15
INSTRUCTION_PERIOD_NS = 1_000_000_000  # 1 Hz re-publication
DT = TICK_NS * 1e-9

CUBE_SIZE = 0.05
PLATE_RADIUS = 0.07
PLATE_HEIGHT = 0.012
GRIPPER_OPEN_CMD = 0.08
GRIPPER_CLOSE_CMD = 0.0
GRIPPER_MAX_WIDTH = 0.08
GRIPPER_SPEED = 0.1  # width change, m/s
HOVER_HEIGHT = 0.15  # TCP height above the grasp/place height for pre-grasp and lift

IMAGE_SIZE = 128
SUPERSAMPLE = 4
JPEG_QUALITY = 90

RGB = tuple[int, int, int]

# Colour palette (RGB). The name in the instruction is the rendered colour.
PALETTE: dict[str, RGB] = {
    "red": (210, 35, 35),
    "green": (40, 160, 55),
    "blue": (35, 75, 215),
    "yellow": (240, 205, 30),
}
PALETTE_NAMES = sorted(PALETTE)

TABLE_RGB = (168, 142, 112)
WALL_TOP_RGB = (205, 212, 222)
WALL_BOTTOM_RGB = (170, 178, 192)
LINK_RGB = (236, 236, 240)
OUTLINE_RGB = (70, 70, 78)
JOINT_RGB = (60, 60, 66)
HAND_RGB = (85, 85, 92)
FINGER_RGB = (35, 35, 38)
LIGHT_DIR = np.array([0.35, -0.45, 1.0]) / np.linalg.norm([0.35, -0.45, 1.0])

# Fixed camera: in front of the robot and to its right, looking back at the workspace.
CAMERA_POSITION = np.array([0.98, -0.86, 0.72])
CAMERA_LOOK_AT = np.array([0.32, 0.03, 0.26])
CAMERA_FX = 128.0

TOPICS: list[tuple[str, str]] = [
    ("/joint_states", "sensor_msgs/msg/JointState"),
    ("/joint_command", "std_msgs/msg/Float64MultiArray"),
    ("/gripper/command", "std_msgs/msg/Float64MultiArray"),
    ("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
    ("/instruction", "std_msgs/msg/String"),
]
TOPIC_RATES_HZ = {
    "/joint_states": 100,
    "/joint_command": 100,
    "/gripper/command": 10,
    "/camera/color/image_raw/compressed": CAMERA_RATE_HZ,
    "/instruction": 1,
}
CAMERA_FRAME_ID = "camera_color_optical_frame"


# ---------------------------------------------------------------------------------------------
# Robot model
# ---------------------------------------------------------------------------------------------


def load_panda() -> tuple[pin.Model, pin.Data]:
    """Load the Panda URDF from example-robot-data, through prowam's robot registry."""
    model = load_robot(ROBOT_NAME).model
    assert [model.names[i] for i in range(1, model.njoints)] == JOINT_NAMES, list(model.names)
    return model, model.createData()


def fk_tcp(model: pin.Model, data: pin.Data, q: np.ndarray) -> pin.SE3:
    """Forward kinematics of the TCP frame."""
    fid = model.getFrameId(EE_FRAME)
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[fid].copy()


def solve_ik(
    model: pin.Model,
    data: pin.Data,
    oMdes: pin.SE3,
    q_init: np.ndarray,
    q_ref: np.ndarray,
    eps: float = 1e-10,
    max_iter: int = 100,
    damp: float = 1e-6,
    k_null: float = 0.004,
) -> np.ndarray:
    """CLIK on the 7 arm joints (damped least squares + posture task in the null space)."""
    fid = model.getFrameId(EE_FRAME)
    q = q_init.copy()
    lower, upper = model.lowerPositionLimit[:7], model.upperPositionLimit[:7]
    for it in range(max_iter):
        # Error between the current and the desired TCP placement, in the local frame
        pin.framesForwardKinematics(model, data, q)
        iMd = data.oMf[fid].actInv(oMdes)
        err = pin.log(iMd).vector
        if it > 0 and np.linalg.norm(err) < eps:
            break
        # Task Jacobian of the log error, restricted to the arm joints
        J = pin.computeFrameJacobian(model, data, q, fid)
        J = -pin.Jlog6(iMd.inverse()) @ J
        Ja = J[:, :7]
        # Damped pseudo-inverse step; the first step also pulls towards the reference posture
        Jpinv = Ja.T @ np.linalg.inv(Ja @ Ja.T + damp * np.eye(6))
        v = -Jpinv @ err
        if it == 0:
            v += (np.eye(7) - Jpinv @ Ja) @ (k_null * (q_ref - q[:7]))
        q[:7] = np.clip(q[:7] + v, lower, upper)
    return q


# ---------------------------------------------------------------------------------------------
# Scripted task
# ---------------------------------------------------------------------------------------------


@dataclass
class Waypoint:
    name: str
    tick: int  # index of the 100 Hz sample at which this pose is reached
    oMtcp: pin.SE3


@dataclass
class Episode:
    index: int
    name: str
    cube_color: str
    plate_color: str
    cube_xy: np.ndarray
    cube_yaw: float
    plate_xy: np.ndarray
    q_start: np.ndarray
    waypoints: list[Waypoint]
    stages: list[tuple[str, int, int]]  # (stage, start tick, end tick)
    close_tick: int
    open_tick: int
    n_ticks: int  # samples are at ticks 0..n_ticks (inclusive)
    start_t_ns: int
    # Filled by simulate()
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))
    tcp_des: list[pin.SE3] = field(default_factory=list)
    attach_tick: int = -1
    tcp_M_cube: pin.SE3 = field(default_factory=pin.SE3.Identity)
    cube_final: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fk_max_err: float = 0.0

    @property
    def instruction(self) -> str:
        return f"pick up the {self.cube_color} cube and place it on the {self.plate_color} plate"

    @property
    def duration_ns(self) -> int:
        return self.n_ticks * TICK_NS


def topdown(p: np.ndarray, yaw: float) -> pin.SE3:
    """TCP placement with the gripper pointing down (z towards -z world), rotated by yaw."""
    R_down = np.diag([1.0, -1.0, -1.0])
    return pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw) @ R_down, np.asarray(p, dtype=float))


def ticks(duration_s: float, scale: float = 1.0, minimum_s: float = 0.2) -> int:
    """Round a duration to a multiple of 0.1 s (so gripper events fall on 10 Hz ticks)."""
    tenths = max(round(duration_s * scale * 10.0), round(minimum_s * 10.0))
    return int(tenths) * (GRIPPER_PERIOD_NS // TICK_NS)


def plan_episode(model: pin.Model, data: pin.Data, index: int, seed: int, duration_scale: float = 1.0) -> Episode:
    """Draw the scene and build the TCP waypoint schedule of one episode."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 0]))
    # Scene: colour pair (all ordered pairs, shuffled once per seed), positions, yaws
    pairs = [(c, p) for c in PALETTE_NAMES for p in PALETTE_NAMES if c != p]
    order = np.random.default_rng(np.random.SeedSequence([seed])).permutation(len(pairs))
    cube_color, plate_color = pairs[int(order[index % len(pairs)])]
    while True:
        cube_xy = np.array([rng.uniform(0.35, 0.6), rng.uniform(-0.25, 0.25)])
        plate_xy = np.array([rng.uniform(0.35, 0.6), rng.uniform(-0.25, 0.25)])
        if np.linalg.norm(cube_xy - plate_xy) >= 0.18:
            break
    cube_yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
    plate_yaw = float(rng.uniform(-np.pi / 6, np.pi / 6))
    q_start = Q_READY + rng.uniform(-0.1, 0.1, 7)
    speed = float(rng.uniform(0.22, 0.38))  # mean Cartesian speed of the transit moves, m/s

    # Key TCP poses: start, pre-grasp, grasp, lift, above plate, place, retreat
    q9 = np.concatenate([q_start, [0.04, 0.04]])
    oM_start = fk_tcp(model, data, q9)
    z_grasp = CUBE_SIZE / 2
    z_place = PLATE_HEIGHT + CUBE_SIZE / 2
    p_pre = np.array([*cube_xy, z_grasp + HOVER_HEIGHT])
    p_grasp = np.array([*cube_xy, z_grasp])
    p_above = np.array([*plate_xy, z_place + HOVER_HEIGHT])
    p_place = np.array([*plate_xy, z_place])
    d_reach = float(np.linalg.norm(p_pre - oM_start.translation))
    d_transport = float(np.linalg.norm(p_above - p_pre))

    # Segment durations (ticks); hold segments are not scaled so the gripper can act
    s = duration_scale
    segments: list[tuple[str, int, pin.SE3]] = [
        ("settle", ticks(0.2, s), oM_start),
        ("pre_grasp", ticks(max(1.2, d_reach / speed), s), topdown(p_pre, cube_yaw)),
        ("hover", ticks(rng.uniform(0.2, 0.8), s), topdown(p_pre, cube_yaw)),
        ("grasp", ticks(rng.uniform(0.6, 0.8), s), topdown(p_grasp, cube_yaw)),
        ("closed", ticks(0.5), topdown(p_grasp, cube_yaw)),
        ("lift", ticks(rng.uniform(0.6, 0.8), s), topdown(p_pre, cube_yaw)),
        ("above_plate", ticks(max(1.0, d_transport / speed), s), topdown(p_above, plate_yaw)),
        ("place", ticks(rng.uniform(0.6, 0.8), s), topdown(p_place, plate_yaw)),
        ("released", ticks(0.4), topdown(p_place, plate_yaw)),
        ("retreat", ticks(rng.uniform(0.6, 0.8), s), topdown(p_above, plate_yaw)),
        ("end", ticks(0.2, s), topdown(p_above, plate_yaw)),
    ]
    waypoints = [Waypoint("start", 0, oM_start)]
    tick = 0
    for name, n, oM in segments:
        tick += n
        waypoints.append(Waypoint(name, tick, oM))
    wp = {w.name: w.tick for w in waypoints}
    close_tick, open_tick, n_ticks = wp["grasp"], wp["place"], wp["end"]
    stages = [
        ("approach", 0, close_tick),
        ("grasp", close_tick, wp["closed"]),
        ("transport", wp["closed"], wp["above_plate"]),
        ("place", wp["above_plate"], wp["released"]),
        ("retreat", wp["released"], n_ticks),
    ]
    return Episode(
        index=index,
        name=f"episode_{index:03d}",
        cube_color=cube_color,
        plate_color=plate_color,
        cube_xy=cube_xy,
        cube_yaw=cube_yaw,
        plate_xy=plate_xy,
        q_start=q_start,
        waypoints=waypoints,
        stages=stages,
        close_tick=close_tick,
        open_tick=open_tick,
        n_ticks=n_ticks,
        start_t_ns=EPOCH_BASE_NS + index * EPISODE_SPACING_NS,
    )


def min_jerk(tau: float) -> float:
    """Minimum-jerk time scaling s(tau), tau in [0, 1]."""
    tau = min(max(tau, 0.0), 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def tcp_path(waypoints: Sequence[Waypoint], tick: float) -> pin.SE3:
    """Desired TCP placement at a (fractional) tick: min-jerk between consecutive waypoints."""
    for w0, w1 in zip(waypoints[:-1], waypoints[1:], strict=True):
        if tick <= w1.tick or w1 is waypoints[-1]:
            span = max(w1.tick - w0.tick, 1)
            sv = min_jerk((tick - w0.tick) / span)
            p = w0.oMtcp.translation + sv * (w1.oMtcp.translation - w0.oMtcp.translation)
            dR = pin.log3(w0.oMtcp.rotation.T @ w1.oMtcp.rotation)
            return pin.SE3(w0.oMtcp.rotation @ pin.exp3(sv * dR), p)
    return waypoints[-1].oMtcp.copy()


def simulate(model: pin.Model, data: pin.Data, ep: Episode) -> None:
    """IK along the TCP path, gripper dynamics, cube attachment; checks FK < 1 mm."""
    n = ep.n_ticks + 1
    q = np.zeros((n, 9))
    q_arm = np.concatenate([ep.q_start, [0.0, 0.0]])
    width = GRIPPER_MAX_WIDTH
    fid = model.getFrameId(EE_FRAME)
    max_err = 0.0
    for k in range(n):
        # Gripper: the width moves at finite speed towards the last command, blocked by the cube
        if k > 0:
            cmd = GRIPPER_CLOSE_CMD if ep.close_tick <= k - 1 < ep.open_tick else GRIPPER_OPEN_CMD
            target = min(max(cmd, 0.0), GRIPPER_MAX_WIDTH)
            if ep.close_tick <= k - 1 < ep.open_tick:
                target = max(target, CUBE_SIZE)
            step = GRIPPER_SPEED * DT
            width = width + float(np.clip(target - width, -step, step))
            if abs(width - CUBE_SIZE) < 1e-9 and ep.attach_tick < 0 and k - 1 >= ep.close_tick:
                ep.attach_tick = k
        # Arm: CLIK warm-started from the previous solution
        oMdes = tcp_path(ep.waypoints, k)
        q_arm = solve_ik(model, data, oMdes, q_arm, ep.q_start)
        q_arm[7:] = width / 2
        q[k] = q_arm
        # Check: FK of the logged joints reproduces the TCP path
        pin.framesForwardKinematics(model, data, q[k])
        err = float(np.linalg.norm(data.oMf[fid].translation - oMdes.translation))
        rot_err = float(np.linalg.norm(pin.log3(data.oMf[fid].rotation.T @ oMdes.rotation)))
        if err >= 1e-3 or rot_err >= 1e-2:
            raise RuntimeError(
                f"{ep.name}: IK failed at tick {k}: position error {err:.2e} m, rotation error {rot_err:.2e} rad"
            )
        max_err = max(max_err, err)
        ep.tcp_des.append(oMdes)
    lift_tick = next(w.tick for w in ep.waypoints if w.name == "closed")
    if ep.attach_tick < 0 or ep.attach_tick >= lift_tick:
        raise RuntimeError(f"{ep.name}: gripper did not close on the cube before the lift")
    if np.any(q[:, :7] < model.lowerPositionLimit[:7]) or np.any(q[:, :7] > model.upperPositionLimit[:7]):
        raise RuntimeError(f"{ep.name}: joint limits violated")
    ep.q = q
    ep.fk_max_err = max_err
    # Cube: rigidly attached to the TCP between contact and the open command
    oMcube0 = cube_pose_initial(ep)
    ep.tcp_M_cube = fk_tcp(model, data, q[ep.attach_tick]).actInv(oMcube0)
    ep.cube_final = (fk_tcp(model, data, q[ep.open_tick]) * ep.tcp_M_cube).translation.copy()
    ep.cube_final[2] = PLATE_HEIGHT + CUBE_SIZE / 2
    if np.linalg.norm(ep.cube_final[:2] - ep.plate_xy) > 0.01:
        raise RuntimeError(f"{ep.name}: cube not placed on the plate")


def cube_pose_initial(ep: Episode) -> pin.SE3:
    return pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, ep.cube_yaw), np.array([*ep.cube_xy, CUBE_SIZE / 2]))


def state_at(model: pin.Model, data: pin.Data, ep: Episode, t_rel_ns: int) -> tuple:
    """Robot configuration (linear interpolation of samples) and cube pose at a time."""
    x = t_rel_ns / TICK_NS
    k0 = min(int(np.floor(x)), ep.n_ticks)
    k1 = min(k0 + 1, ep.n_ticks)
    a = x - k0
    q = (1.0 - a) * ep.q[k0] + a * ep.q[k1]
    if x < ep.attach_tick:
        oMcube = cube_pose_initial(ep)
    elif x < ep.open_tick:
        oMcube = fk_tcp(model, data, q) * ep.tcp_M_cube
    else:
        oMcube = fk_tcp(model, data, ep.q[ep.open_tick]) * ep.tcp_M_cube
        oMcube.translation = ep.cube_final
    return q, oMcube


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    oMc: pin.SE3  # world <- camera (OpenCV optical frame: x right, y down, z forward)

    @staticmethod
    def look_at(position: np.ndarray, target: np.ndarray, size: int, fx: float) -> Camera:
        forward = (target - position) / np.linalg.norm(target - position)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.column_stack([right, down, forward])
        c = (size - 1) / 2.0
        return Camera(size, size, fx, fx, c, c, pin.SE3(R, position.astype(float)))

    def to_cam(self, p_world: np.ndarray) -> np.ndarray:
        pw = np.atleast_2d(p_world)
        return (pw - self.oMc.translation) @ self.oMc.rotation

    def project(self, p_world: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (scaled for supersampling) and depth of world points."""
        pc = self.to_cam(p_world)
        z = pc[:, 2]
        if np.any(z < 0.05):
            raise ValueError("point behind the camera")
        u = (self.fx * pc[:, 0] / z + self.cx + 0.5) * scale - 0.5
        v = (self.fy * pc[:, 1] / z + self.cy + 0.5) * scale - 0.5
        return np.column_stack([u, v]), z

    def to_json(self) -> dict[str, Any]:
        T = self.oMc.homogeneous
        return {
            "model": "pinhole",
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
            "frame_id": CAMERA_FRAME_ID,
            "convention": "OpenCV optical frame (x right, y down, z forward); T_world_camera",
            "position": _r(self.oMc.translation),
            "look_at": _r(CAMERA_LOOK_AT),
            "T_world_camera": [_r(row) for row in T],
        }


def make_camera() -> Camera:
    return Camera.look_at(CAMERA_POSITION, CAMERA_LOOK_AT, IMAGE_SIZE, CAMERA_FX)


def _scale(rgb: RGB, f: float) -> RGB:
    r, g, b = (int(round(min(255.0, c * f))) for c in rgb)
    return r, g, b


def _shade(rgb: RGB, normal: np.ndarray) -> RGB:
    """Lambert-like shading of a face with a fixed light direction."""
    return _scale(rgb, 0.55 + 0.45 * max(0.0, float(normal @ LIGHT_DIR)))


class Canvas:
    """Painter's-algorithm renderer on a supersampled RGB buffer."""

    def __init__(self, cam: Camera) -> None:
        self.cam = cam
        self.ss = SUPERSAMPLE
        self.fx = cam.fx * self.ss
        h, w = cam.height * self.ss, cam.width * self.ss
        # Wall: smooth vertical gradient
        a = np.linspace(0.0, 1.0, h)[:, None, None]
        top, bottom = np.array(WALL_TOP_RGB, float), np.array(WALL_BOTTOM_RGB, float)
        self.img = np.ascontiguousarray(np.broadcast_to((1 - a) * top + a * bottom, (h, w, 3)).round().astype(np.uint8))
        self.items: list[tuple[float, int, str, Any]] = []

    def _px(self, pts: np.ndarray) -> np.ndarray:
        return np.round(pts).astype(np.int32)

    def polygon_now(self, pts_world: np.ndarray, rgb: RGB) -> None:
        uv, _ = self.cam.project(pts_world, self.ss)
        cv2.fillPoly(self.img, [self._px(uv)], rgb, lineType=cv2.LINE_AA)

    def polygon(self, pts_world: np.ndarray, rgb: RGB, bias: float = 0.0) -> None:
        uv, z = self.cam.project(pts_world, self.ss)
        self.items.append((float(z.mean()) + bias, len(self.items), "poly", (uv, rgb)))

    def segment(
        self,
        p0: np.ndarray,
        p1: np.ndarray,
        radius: float,
        rgb: RGB,
        outline: bool = True,
    ) -> None:
        uv, z = self.cam.project(np.array([p0, p1]), self.ss)
        thick = max(1, int(round(2.0 * radius * self.fx / float(z.mean()))))
        self.items.append((float(z.mean()), len(self.items), "seg", (uv, thick, rgb, outline)))

    def ball(self, p: np.ndarray, radius: float, rgb: RGB) -> None:
        uv, z = self.cam.project(np.array([p]), self.ss)
        r = max(1, int(round(radius * self.fx / float(z[0]))))
        self.items.append((float(z[0]) - radius, len(self.items), "ball", (uv[0], r, rgb)))

    def flush(self) -> np.ndarray:
        # Painter's order: far to near; ties keep insertion order
        for _, _, kind, args in sorted(self.items, key=lambda it: (-it[0], it[1])):
            if kind == "poly":
                uv, rgb = args
                cv2.fillPoly(self.img, [self._px(uv)], rgb, lineType=cv2.LINE_AA)
            elif kind == "seg":
                uv, thick, rgb, outline = args
                a, b = tuple(self._px(uv[0])), tuple(self._px(uv[1]))
                if outline:
                    cv2.line(self.img, a, b, OUTLINE_RGB, thick + 2 * self.ss, cv2.LINE_AA)
                cv2.line(self.img, a, b, rgb, thick, cv2.LINE_AA)
            else:
                c, r, rgb = args
                cv2.circle(self.img, tuple(self._px(c)), r, rgb, -1, cv2.LINE_AA)
        self.items.clear()
        return cv2.resize(self.img, (self.cam.width, self.cam.height), interpolation=cv2.INTER_AREA)


def box_corners(oM: pin.SE3, size: float) -> np.ndarray:
    h = size / 2
    local = np.array([[x, y, z] for z in (-h, h) for y in (-h, h) for x in (-h, h)])
    return local @ oM.rotation.T + oM.translation


def render(model: pin.Model, data: pin.Data, cam: Camera, ep: Episode, q: np.ndarray, oMcube: pin.SE3) -> np.ndarray:
    """Render one RGB frame (uint8, HxWx3)."""
    cv = Canvas(cam)
    # Table top and its front/side faces
    x0, x1, y0, y1, th = -0.45, 0.95, -0.65, 0.65, 0.04
    top = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
    cv.polygon_now(top, TABLE_RGB)
    front = np.array([[x1, y0, 0], [x1, y1, 0], [x1, y1, -th], [x1, y0, -th]], float)
    side = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y0, -th], [x0, y0, -th]], float)
    cv.polygon_now(front, _scale(TABLE_RGB, 0.7))
    cv.polygon_now(side, _scale(TABLE_RGB, 0.55))
    # Plate: darker rim (cylinder side) then the top ellipse, in the plate colour
    ang = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    circ = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)]) * PLATE_RADIUS
    circ[:, :2] += ep.plate_xy
    plate_rgb = PALETTE[ep.plate_color]
    cv.polygon_now(circ + [0, 0, 0.0005], _scale(plate_rgb, 0.6))
    cv.polygon_now(circ + [0, 0, PLATE_HEIGHT], plate_rgb)
    rim = circ * [0.8, 0.8, 1] + [*(0.2 * ep.plate_xy), PLATE_HEIGHT + 0.0005]
    cv.polygon_now(rim, _scale(plate_rgb, 0.88))
    # Cube shadow on the table (when lifted) for depth perception
    corners = box_corners(oMcube, CUBE_SIZE)
    on_plate = np.linalg.norm(oMcube.translation[:2] - ep.plate_xy) < PLATE_RADIUS
    support = PLATE_HEIGHT if on_plate else 0.0
    if oMcube.translation[2] > support + CUBE_SIZE / 2 + 0.003:
        foot = corners[:4].copy()
        foot[:, 2] = support + 0.0008
        foot = foot[[0, 1, 3, 2]]
        shadow_base = plate_rgb if on_plate else TABLE_RGB
        cv.polygon_now(foot, _scale(shadow_base, 0.65))
    # Cube: visible faces, shaded in the cube colour
    cube_rgb = PALETTE[ep.cube_color]
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    cam_pos = cam.oMc.translation
    for f in faces:
        pts = corners[f]
        centre = pts.mean(axis=0)
        normal = centre - oMcube.translation
        normal /= np.linalg.norm(normal)
        if normal @ (cam_pos - centre) > 0:
            cv.polygon(pts, _shade(cube_rgb, normal))
    # Arm: thick segments between joint frames (oMi), hand bar and the two fingers
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    o = [data.oMi[i].translation.copy() for i in range(model.njoints)]
    oMhand = data.oMf[model.getFrameId("panda_hand")]
    chain = [
        (np.zeros(3), o[1], 0.065),
        (o[1], o[3], 0.05),
        (o[3], o[4], 0.048),
        (o[4], o[5], 0.045),
        (o[5], o[7], 0.042),
        (o[7], oMhand.translation, 0.036),
    ]
    cv.segment(np.array([0, 0, 0.0]), np.array([0, 0, 0.05]), 0.09, JOINT_RGB, outline=False)
    for p0, p1, r in chain:
        cv.segment(p0, p1, r, LINK_RGB)
    for i in (1, 4, 5, 7):
        cv.ball(o[i], 0.05, JOINT_RGB)
    cv.segment(
        oMhand * np.array([0, 0.09, 0.035]),
        oMhand * np.array([0, -0.09, 0.035]),
        0.026,
        HAND_RGB,
        outline=False,
    )
    for name in ("panda_leftfinger", "panda_rightfinger"):
        oMf = data.oMf[model.getFrameId(name)]
        cv.segment(
            oMf * np.array([0, 0, 0.0]),
            oMf * np.array([0, 0, 0.052]),
            0.008,
            FINGER_RGB,
            outline=False,
        )
    return cv.flush()


def encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------


def build_records(
    model: pin.Model, data: pin.Data, cam: Camera, ep: Episode, seed: int
) -> tuple[list[LogMessage], dict[str, Any]]:
    """All messages of an episode, sorted by receive time, and the gripper event times."""
    t0 = ep.start_t_ns
    end = ep.duration_ns
    jitter = {
        topic: np.random.default_rng(np.random.SeedSequence([seed, ep.index, 1 + i]))
        for i, (topic, _) in enumerate(TOPICS)
    }
    recs: list[LogMessage] = []
    # Joint states: 100 Hz, velocity from central finite differences
    vel = np.gradient(ep.q, DT, axis=0)
    for k in range(ep.n_ticks + 1):
        stamp = t0 + k * TICK_NS
        rx = stamp + int(jitter["/joint_states"].integers(0, 2_000_001))
        msg = {
            "header": header(stamp, ""),
            "name": list(JOINT_NAMES),
            "position": [float(v) for v in ep.q[k]],
            "velocity": [float(v) for v in vel[k]],
            "effort": [],
        }
        recs.append(LogMessage(rx, "/joint_states", msg, k))
    # Joint command (action): the next IK sample of the 7 arm joints and the commanded
    # gripper width, 100 Hz
    for k in range(ep.n_ticks + 1):
        stamp = t0 + k * TICK_NS
        rx = stamp + int(jitter["/joint_command"].integers(0, 1_000_001))
        width = GRIPPER_CLOSE_CMD if ep.close_tick <= k < ep.open_tick else GRIPPER_OPEN_CMD
        target = [*ep.q[min(k + 1, ep.n_ticks), :7], width]
        recs.append(LogMessage(rx, "/joint_command", f64_array(target), k))
    # Gripper command: 10 Hz, commanded width
    close_rx: list[int] = []
    open_rx: list[int] = []
    step = GRIPPER_PERIOD_NS // TICK_NS
    for j, k in enumerate(range(0, ep.n_ticks + 1, step)):
        stamp = t0 + k * TICK_NS
        rx = stamp + int(jitter["/gripper/command"].integers(0, 1_000_001))
        closed = ep.close_tick <= k < ep.open_tick
        width = GRIPPER_CLOSE_CMD if closed else GRIPPER_OPEN_CMD
        (close_rx if closed else open_rx).append(rx)
        recs.append(LogMessage(rx, "/gripper/command", f64_array([width]), j))
    # Camera: 15 Hz exposures, 25-35 ms transport latency
    cam_topic = "/camera/color/image_raw/compressed"
    j = 0
    while (t_rel := j * 10**9 // CAMERA_RATE_HZ) <= end:
        q, oMcube = state_at(model, data, ep, t_rel)
        jpeg = encode_jpeg(render(model, data, cam, ep, q, oMcube))
        rx = t0 + t_rel + int(jitter[cam_topic].integers(25_000_000, 35_000_001))
        msg = {"header": header(t0 + t_rel, CAMERA_FRAME_ID), "format": "jpeg", "data": jpeg}
        recs.append(LogMessage(rx, cam_topic, msg, j))
        j += 1
    # Instruction: at t=0 and every second
    j = 0
    while (t_rel := j * INSTRUCTION_PERIOD_NS) <= end:
        rx = t0 + t_rel + int(jitter["/instruction"].integers(0, 1_000_001))
        recs.append(LogMessage(rx, "/instruction", {"data": ep.instruction}, j))
        j += 1
    order = {topic: i for i, (topic, _) in enumerate(TOPICS)}
    recs.sort(key=lambda r: (r.t_ns, order[r.topic], r.seq))
    first_open_after = [t for t in open_rx if t > close_rx[0]]
    events = {"close_rx": close_rx[0], "open_rx": first_open_after[0]}
    return recs, events


def write_episode(out: Path, ep: Episode, recs: list[LogMessage]) -> None:
    """Write the same messages as ROS1 bag, ROS2 sqlite3 bag and MCAP (ros2msg, CDR)."""
    types = dict(TOPICS)
    meta = {"episode": f"{ep.index:03d}"}
    write_log(out / "ros1" / f"{ep.name}.bag", "ros1", types, recs)
    write_log(out / "ros2_sqlite3" / ep.name, "ros2-sqlite3", types, recs, metadata=meta)
    write_log(out / "mcap" / f"{ep.name}.mcap", "mcap", types, recs, metadata=meta)


# ---------------------------------------------------------------------------------------------
# Ground truth and main
# ---------------------------------------------------------------------------------------------


def _r(x: Any, nd: int = 6) -> Any:
    """Round floats (recursively) for a tidy, stable JSON."""
    if isinstance(x, np.ndarray):
        return [_r(v, nd) for v in x.tolist()]
    if isinstance(x, list | tuple):
        return [_r(v, nd) for v in x]
    if isinstance(x, float | np.floating):
        return round(float(x), nd)
    return x


def episode_ground_truth(ep: Episode, recs: list[LogMessage], events: dict[str, Any]) -> dict:
    t0 = ep.start_t_ns
    counts: dict[str, int] = {topic: 0 for topic, _ in TOPICS}
    for r in recs:
        counts[r.topic] += 1
    return {
        "name": ep.name,
        "index": ep.index,
        "instruction": ep.instruction,
        "cube_color": ep.cube_color,
        "cube_color_rgb": list(PALETTE[ep.cube_color]),
        "plate_color": ep.plate_color,
        "plate_color_rgb": list(PALETTE[ep.plate_color]),
        "cube_size_m": CUBE_SIZE,
        "cube_position": _r([*ep.cube_xy, CUBE_SIZE / 2]),
        "cube_yaw": _r(ep.cube_yaw),
        "cube_final_position": _r(ep.cube_final),
        "plate_position": _r([*ep.plate_xy, PLATE_HEIGHT]),
        "plate_radius_m": PLATE_RADIUS,
        "plate_height_m": PLATE_HEIGHT,
        "duration_s": _r(ep.duration_ns * 1e-9),
        "start_t_ns": t0,
        "end_t_ns": t0 + ep.duration_ns,
        "gripper_close_t_ns": events["close_rx"],
        "gripper_close_t_s": _r((events["close_rx"] - t0) * 1e-9, 9),
        "gripper_open_t_ns": events["open_rx"],
        "gripper_open_t_s": _r((events["open_rx"] - t0) * 1e-9, 9),
        "gripper_events": [
            {
                "event": "close",
                "command_width_m": GRIPPER_CLOSE_CMD,
                "stamp_t_s": _r(ep.close_tick * DT),
                "t_ns": events["close_rx"],
                "t_s": _r((events["close_rx"] - t0) * 1e-9, 9),
            },
            {
                "event": "open",
                "command_width_m": GRIPPER_OPEN_CMD,
                "stamp_t_s": _r(ep.open_tick * DT),
                "t_ns": events["open_rx"],
                "t_s": _r((events["open_rx"] - t0) * 1e-9, 9),
            },
        ],
        "grasp_contact_t_s": _r(ep.attach_tick * DT),
        "stages": [{"stage": s, "start_s": _r(a * DT), "end_s": _r(b * DT)} for s, a, b in ep.stages],
        "tcp_waypoints": [
            {
                "name": w.name,
                "t_s": _r(w.tick * DT),
                "position": _r(w.oMtcp.translation),
                "quaternion_xyzw": _r(pin.Quaternion(w.oMtcp.rotation).coeffs()),
            }
            for w in ep.waypoints
        ],
        "q_start": _r(ep.q_start),
        "fk_max_error_m": float(f"{ep.fk_max_err:.3e}"),
        "message_counts": counts,
    }


def clean_outputs(out: Path) -> None:
    """Remove previously generated episodes (writers refuse to overwrite)."""
    for sub, pattern in (("ros1", "episode_*.bag"), ("mcap", "episode_*.mcap")):
        for p in sorted((out / sub).glob(pattern)):
            p.unlink()
    for p in sorted((out / "ros2_sqlite3").glob("episode_*")):
        shutil.rmtree(p)
    for sub in ("ros1", "ros2_sqlite3", "mcap"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def generate(
    out: Path | str,
    episodes: int = 10,
    seed: int = 0,
    duration_scale: float = 1.0,
    verbose: bool = False,
) -> dict[str, Any]:
    """Generate all episodes into ``out``; returns the ground-truth dict (also written)."""
    out = Path(out)
    clean_outputs(out)
    model, data = load_panda()
    cam = make_camera()
    gt_episodes = []
    for i in range(episodes):
        # Plan, solve IK, render and write one episode
        ep = plan_episode(model, data, i, seed, duration_scale)
        simulate(model, data, ep)
        recs, events = build_records(model, data, cam, ep, seed)
        write_episode(out, ep, recs)
        gt_episodes.append(episode_ground_truth(ep, recs, events))
        if verbose:
            print(f"{ep.name}: {ep.duration_ns * 1e-9:.1f} s, {ep.instruction!r}, FK max error {ep.fk_max_err:.2e} m")
    gt = {
        "generator": "sample_data/generate.py",
        "seed": seed,
        "duration_scale": duration_scale,
        "epoch_base_ns": EPOCH_BASE_NS,
        "time_convention": "t_ns are receive (log) times in integer ns since the epoch; *_s are relative to start_t_ns",
        "robot": {
            "name": ROBOT_NAME,
            "package": "example-robot-data",
            "urdf": URDF_RELPATH,
            "ee_frame": EE_FRAME,
            "arm_joints": ARM_JOINTS,
            "finger_joints": FINGER_JOINTS,
            "base_position": [0.0, 0.0, 0.0],
            "table_height_m": 0.0,
        },
        "camera": cam.to_json(),
        "topics": {topic: {"type": msgtype, "rate_hz": TOPIC_RATES_HZ[topic]} for topic, msgtype in TOPICS},
        "palette": {k: list(v) for k, v in PALETTE.items()},
        "episodes": gt_episodes,
    }
    text = json.dumps(gt, indent=2, sort_keys=True) + "\n"
    (out / "ground_truth.json").write_text(text, encoding="utf-8")
    return gt


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--duration-scale",
        type=float,
        default=1.0,
        help="scale the motion segments (tests use < 1 for speed)",
    )
    args = parser.parse_args(argv)
    generate(args.out, args.episodes, args.seed, args.duration_scale, verbose=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
