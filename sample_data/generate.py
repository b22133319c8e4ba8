"""Deterministic sample-data generator for prowam.

A scripted Franka Panda picks a coloured cube and places it on a coloured plate. The TCP
(``panda_hand_tcp``) follows minimum-jerk Cartesian segments between waypoints, the arm joint
trajectory comes from Pinocchio CLIK (damped least squares, warm-started), and a plain OpenCV
pinhole renderer draws a 128x128 RGB camera stream. Every episode is written with identical
messages as a ROS1 bag, a ROS2 sqlite3 bag and a standalone ROS2 MCAP file, plus a
``ground_truth.json`` describing the scene, the gripper events and the task stages.

The world (robot, scene distribution, planner pieces, camera and renderer) lives in
:mod:`prowam_env.world`, shared with the gymnasium environment ``prowam/PickPlace-v0``; this
script adds the episode timeline, the ROS messages and the ground truth.

The multi-step tasks of :mod:`prowam_env.tasks` (``--task roundtrip``: there and back between two
plates; ``--task stack``: two cubes onto one plate in order) are written the same way, on demand
(nothing of them is committed), with their own ground truth (every gripper event, the stages of
each leg); ``sample_data/mapping.toml`` ingests them unchanged (same topics).

Usage::

    python sample_data/generate.py [--out sample_data] [--episodes 40] [--seed 0]
    python sample_data/generate.py --task roundtrip --episodes 40 --out runs/roundtrip/logs --formats mcap
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pinocchio as pin

from prowam_data.readers.logwriter import LogMessage, f64_array, header, write_log
from prowam_env.tasks import TASKS, TaskScene, draw_task_episode, plan_task
from prowam_env.world import (
    ARM_JOINTS,
    CAMERA_FRAME_ID,
    CUBE_SIZE,
    DT,
    EE_FRAME,
    FINGER_JOINTS,
    FPS,
    GRIPPER_CLOSE_CMD,
    GRIPPER_MAX_WIDTH,
    GRIPPER_OPEN_CMD,
    GRIPPER_PERIOD_NS,
    JOINT_NAMES,
    PALETTE,
    PLATE_HEIGHT,
    PLATE_RADIUS,
    ROBOT_NAME,
    TICK_NS,
    URDF_RELPATH,
    Camera,
    Plan,
    Scene,
    Waypoint,
    draw_episode,
    dropped,
    fk_tcp,
    gripper_step,
    load_panda,
    make_camera,
    plan_waypoints,
    render,
    render_objects,
    solve_ik,
    tcp_path,
)
from prowam_env.world import round_floats as _r

__all__ = [  # the world names tests and tools use through this script, plus its own
    "CUBE_SIZE",
    "TICK_NS",
    "Episode",
    "Waypoint",
    "generate",
    "load_panda",
    "main",
    "plan_episode",
    "simulate",
    "tcp_path",
]

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------

EPOCH_BASE_NS = 1_700_000_000 * 10**9
EPISODE_SPACING_NS = 3600 * 10**9  # one hour between episode starts
CAMERA_RATE_HZ = FPS
INSTRUCTION_PERIOD_NS = 1_000_000_000  # 1 Hz re-publication
JPEG_QUALITY = 80  # 40 episodes in three formats within issue 2's 25 MB (22.9 MB measured)

TOPICS: list[tuple[str, str]] = [
    ("/joint_states", "sensor_msgs/msg/JointState"),
    ("/joint_command", "std_msgs/msg/Float64MultiArray"),
    ("/gripper/command", "std_msgs/msg/Float64MultiArray"),
    ("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
    ("/instruction", "std_msgs/msg/String"),
]
JOINT_RATE_HZ = 50  # joint topics: issue 2's lowest rate, half the 100 Hz simulation tick
JOINT_EVERY = 10**9 // JOINT_RATE_HZ // TICK_NS  # ticks between joint messages
# Log compression, per writer: ROS1 bz2 chunks, rosbag2 zstd file mode (MCAP: zstd chunks)
COMPRESSION = {"ros1": "bz2", "ros2-sqlite3": "file"}
TOPIC_RATES_HZ = {
    "/joint_states": JOINT_RATE_HZ,
    "/joint_command": JOINT_RATE_HZ,
    "/gripper/command": 10,
    "/camera/color/image_raw/compressed": CAMERA_RATE_HZ,
    "/instruction": 1,
}


# ---------------------------------------------------------------------------------------------
# Scripted task
# ---------------------------------------------------------------------------------------------


@dataclass
class Episode:
    index: int
    name: str
    scene: Scene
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
        return self.scene.instruction

    @property
    def duration_ns(self) -> int:
        return self.n_ticks * TICK_NS

    def closed(self, tick: int) -> bool:
        """Is the gripper commanded closed at ``tick``?"""
        return self.close_tick <= tick < self.open_tick

    def frame(self, model: pin.Model, data: pin.Data, cam: Camera, t_rel_ns: int) -> np.ndarray:
        """The camera image at ``t_rel_ns`` after the start."""
        q, oMcube = state_at(model, data, self, t_rel_ns)
        return render(model, data, cam, self.scene, q, oMcube)


def plan_episode(model: pin.Model, data: pin.Data, index: int, seed: int, duration_scale: float = 1.0) -> Episode:
    """Draw the scene and build the TCP waypoint schedule of one episode."""
    scene, timing = draw_episode(seed, index)
    waypoints = plan_waypoints(model, data, scene, timing, duration_scale)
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
        scene=scene,
        waypoints=waypoints,
        stages=stages,
        close_tick=close_tick,
        open_tick=open_tick,
        n_ticks=n_ticks,
        start_t_ns=EPOCH_BASE_NS + index * EPISODE_SPACING_NS,
    )


def gripper_widths(n_ticks: int, closed: Callable[[int], bool]) -> np.ndarray:
    """The gripper width at ticks 0..n_ticks: it moves at finite speed towards the last command
    (``closed(k - 1)``), blocked at the cube width while closing (the demonstrations always close on one)."""
    widths = np.empty(n_ticks + 1)
    width = GRIPPER_MAX_WIDTH
    for k in range(n_ticks + 1):
        if k > 0:
            closing = closed(k - 1)
            cmd = GRIPPER_CLOSE_CMD if closing else GRIPPER_OPEN_CMD
            width = gripper_step(width, cmd, DT, min_width=CUBE_SIZE if closing else 0.0)
        widths[k] = width
    return widths


def contact_tick(widths: np.ndarray, close_tick: int) -> int:
    """The first tick after ``close_tick`` at which the fingers touch the cube (-1 if none)."""
    touching = np.flatnonzero(np.abs(widths[close_tick + 1 :] - CUBE_SIZE) < 1e-9)
    return int(close_tick + 1 + touching[0]) if len(touching) else -1


def track_tcp(
    model: pin.Model, data: pin.Data, name: str, waypoints: Sequence[Waypoint], q_start: np.ndarray, widths: np.ndarray
) -> tuple[np.ndarray, list[pin.SE3], float]:
    """(q per tick, desired TCP per tick, max FK error): CLIK warm-started from the previous tick along
    the TCP path, the fingers at ``widths``; checks that FK of the joints reproduces the path (< 1 mm,
    < 0.01 rad) within the joint limits."""
    q = np.zeros((len(widths), 9))
    q_arm = np.concatenate([q_start, [0.0, 0.0]])
    fid = model.getFrameId(EE_FRAME)
    max_err = 0.0
    tcp_des = []
    for k, width in enumerate(widths):
        oMdes = tcp_path(waypoints, k)
        q_arm = solve_ik(model, data, oMdes, q_arm, q_start)
        q_arm[7:] = width / 2
        q[k] = q_arm
        pin.framesForwardKinematics(model, data, q[k])
        err = float(np.linalg.norm(data.oMf[fid].translation - oMdes.translation))
        rot_err = float(np.linalg.norm(pin.log3(data.oMf[fid].rotation.T @ oMdes.rotation)))
        if err >= 1e-3 or rot_err >= 1e-2:
            raise RuntimeError(
                f"{name}: IK failed at tick {k}: position error {err:.2e} m, rotation error {rot_err:.2e} rad"
            )
        max_err = max(max_err, err)
        tcp_des.append(oMdes)
    if np.any(q[:, :7] < model.lowerPositionLimit[:7]) or np.any(q[:, :7] > model.upperPositionLimit[:7]):
        raise RuntimeError(f"{name}: joint limits violated")
    return q, tcp_des, max_err


def simulate(model: pin.Model, data: pin.Data, ep: Episode) -> None:
    """IK along the TCP path, gripper dynamics, cube attachment; checks FK < 1 mm."""
    widths = gripper_widths(ep.n_ticks, ep.closed)
    ep.attach_tick = contact_tick(widths, ep.close_tick)
    q, ep.tcp_des, max_err = track_tcp(model, data, ep.name, ep.waypoints, ep.scene.q_start, widths)
    lift_tick = next(w.tick for w in ep.waypoints if w.name == "closed")
    if ep.attach_tick < 0 or ep.attach_tick >= lift_tick:
        raise RuntimeError(f"{ep.name}: gripper did not close on the cube before the lift")
    ep.q = q
    ep.fk_max_err = max_err
    # Cube: rigidly attached to the TCP between contact and the open command
    oMcube0 = ep.scene.cube_pose()
    ep.tcp_M_cube = fk_tcp(model, data, q[ep.attach_tick]).actInv(oMcube0)
    ep.cube_final = (fk_tcp(model, data, q[ep.open_tick]) * ep.tcp_M_cube).translation.copy()
    ep.cube_final[2] = PLATE_HEIGHT + CUBE_SIZE / 2
    if np.linalg.norm(ep.cube_final[:2] - ep.scene.plate_xy) > 0.01:
        raise RuntimeError(f"{ep.name}: cube not placed on the plate")


def state_at(model: pin.Model, data: pin.Data, ep: Episode, t_rel_ns: int) -> tuple:
    """Robot configuration (linear interpolation of samples) and cube pose at a time."""
    x = t_rel_ns / TICK_NS
    k0 = min(int(np.floor(x)), ep.n_ticks)
    k1 = min(k0 + 1, ep.n_ticks)
    a = x - k0
    q = (1.0 - a) * ep.q[k0] + a * ep.q[k1]
    if x < ep.attach_tick:
        oMcube = ep.scene.cube_pose()
    elif x < ep.open_tick:
        oMcube = fk_tcp(model, data, q) * ep.tcp_M_cube
    else:
        oMcube = fk_tcp(model, data, ep.q[ep.open_tick]) * ep.tcp_M_cube
        oMcube.translation = ep.cube_final
    return q, oMcube


# ---------------------------------------------------------------------------------------------
# Multi-step tasks (prowam_env.tasks): the same timeline with several legs and cubes
# ---------------------------------------------------------------------------------------------


@dataclass
class TaskEpisode:
    """One episode of a multi-step task: its scene, plan and, after :func:`simulate_task`, the joints
    per 100 Hz tick and every cube's track (rigidly held from contact to the leg's open command)."""

    index: int
    name: str
    scene: TaskScene
    plan: Plan
    stages: list[tuple[str, int, int]]  # (stage, start tick, end tick)
    n_ticks: int
    start_t_ns: int
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))
    tcp_des: list[pin.SE3] = field(default_factory=list)
    attach_ticks: list[int] = field(default_factory=list)  # per leg
    tcp_M_cube: list[pin.SE3] = field(default_factory=list)  # per leg
    cube_rest: list[list[tuple[int, pin.SE3]]] = field(default_factory=list)  # per cube: (from tick, pose at rest)
    fk_max_err: float = 0.0

    @property
    def instruction(self) -> str:
        return self.scene.instruction

    @property
    def duration_ns(self) -> int:
        return self.n_ticks * TICK_NS

    def closed(self, tick: int) -> bool:
        return self.plan.closed_at(tick)

    def cube_poses(self, model: pin.Model, data: pin.Data, x: float, q: np.ndarray) -> list[pin.SE3]:
        """Every cube's placement at (fractional) tick ``x`` with the arm at ``q``."""
        poses = []
        for c in range(len(self.scene.cube_colors)):
            pose = self.cube_rest[c][0][1]
            for tick, rest in self.cube_rest[c]:
                if x >= tick:
                    pose = rest
            for leg, (attach, (_, open_tick)) in enumerate(zip(self.attach_ticks, self.plan.closed, strict=True)):
                if self.scene.legs[leg].cube == c and attach <= x < open_tick:
                    pose = fk_tcp(model, data, q) * self.tcp_M_cube[leg]
            poses.append(pose)
        return poses

    def frame(self, model: pin.Model, data: pin.Data, cam: Camera, t_rel_ns: int) -> np.ndarray:
        x = t_rel_ns / TICK_NS
        k0 = min(int(np.floor(x)), self.n_ticks)
        k1 = min(k0 + 1, self.n_ticks)
        q = (1.0 - (x - k0)) * self.q[k0] + (x - k0) * self.q[k1]
        plates = list(zip(self.scene.plate_xy, self.scene.plate_colors, strict=True))
        cubes = list(zip(self.cube_poses(model, data, x, q), self.scene.cube_colors, strict=True))
        return render_objects(model, data, cam, plates, cubes, q)


def plan_task_episode(
    model: pin.Model, data: pin.Data, task: str, index: int, seed: int, duration_scale: float = 1.0
) -> TaskEpisode:
    """Draw the scene of ``task``'s episode ``index`` and plan all its legs; stages per leg k:
    approach_k (leg start to the close command), grasp_k, transport_k, place_k, retreat_k; then rest."""
    scene, timing = draw_task_episode(task, seed, index)
    plan = plan_task(model, data, scene, timing, duration_scale)
    wp = {w.name: w.tick for w in plan.waypoints}
    stages: list[tuple[str, int, int]] = []
    start = 0
    for k in range(1, len(scene.legs) + 1):
        marks = [start, wp[f"grasp_{k}"], wp[f"closed_{k}"], wp[f"above_{k}"], wp[f"released_{k}"], wp[f"retreat_{k}"]]
        for name, a, b in zip(
            ("approach", "grasp", "transport", "place", "retreat"), marks[:-1], marks[1:], strict=True
        ):
            stages.append((f"{name}_{k}", a, b))
        start = marks[-1]
    stages.append(("rest", start, plan.end_tick))
    return TaskEpisode(index, f"episode_{index:03d}", scene, plan, stages, plan.end_tick,
                       EPOCH_BASE_NS + index * EPISODE_SPACING_NS)  # fmt: skip


def simulate_task(model: pin.Model, data: pin.Data, ep: TaskEpisode) -> None:
    """IK along the TCP path, gripper dynamics, each leg's cube attached at contact and dropped onto
    its target at the open command; checks FK < 1 mm and every place within 1 cm of its target."""
    widths = gripper_widths(ep.n_ticks, ep.closed)
    attach = [contact_tick(widths, close_tick) for close_tick, _ in ep.plan.closed]
    q, ep.tcp_des, max_err = track_tcp(model, data, ep.name, ep.plan.waypoints, ep.scene.q_start, widths)
    ep.q, ep.fk_max_err, ep.attach_ticks = q, max_err, attach
    # Cube tracks: rest, held from contact, dropped at the open command onto the support below
    poses = ep.scene.cube_poses()
    ep.cube_rest = [[(0, pose)] for pose in poses]
    wp = {w.name: w.tick for w in ep.plan.waypoints}
    for leg_i, (leg, (_, open_tick)) in enumerate(zip(ep.scene.legs, ep.plan.closed, strict=True)):
        if attach[leg_i] < 0 or attach[leg_i] >= wp[f"closed_{leg_i + 1}"]:
            raise RuntimeError(f"{ep.name}: gripper did not close on cube {leg.cube} before lift {leg_i + 1}")
        tcp_M_cube = fk_tcp(model, data, q[attach[leg_i]]).actInv(poses[leg.cube])
        ep.tcp_M_cube.append(tcp_M_cube)
        held = fk_tcp(model, data, q[open_tick]) * tcp_M_cube
        others = [c for j, c in enumerate(poses) if j != leg.cube]
        poses[leg.cube] = dropped(held, list(ep.scene.plate_xy), others)
        p = poses[leg.cube].translation
        ep.cube_rest[leg.cube].append((open_tick, poses[leg.cube]))
        if leg.onto_cube:
            target = poses[leg.target].translation[:2]
            expected_z = float(poses[leg.target].translation[2]) + CUBE_SIZE
        else:
            target, expected_z = ep.scene.plate_xy[leg.target], PLATE_HEIGHT + CUBE_SIZE / 2
        if np.linalg.norm(p[:2] - target) > 0.01 or abs(p[2] - expected_z) > 1e-9:
            raise RuntimeError(f"{ep.name}: leg {leg_i + 1} did not place cube {leg.cube} on its target")


def task_ground_truth(ep: TaskEpisode, recs: list[LogMessage], events: dict[str, Any]) -> dict:
    """The ground truth of a multi-step episode: objects, legs, gripper events, stages, waypoints."""
    t0 = ep.start_t_ns
    counts: dict[str, int] = {topic: 0 for topic, _ in TOPICS}
    for r in recs:
        counts[r.topic] += 1
    finals = [track[-1][1].translation for track in ep.cube_rest]
    return {
        "name": ep.name,
        "index": ep.index,
        "task": ep.scene.task,
        "instruction": ep.instruction,
        "cubes": [
            {
                "color": c,
                "color_rgb": list(PALETTE[c]),
                "position": _r(pose.translation),
                "yaw": _r(float(yaw)),
                "final_position": _r(final),
            }
            for c, pose, yaw, final in zip(
                ep.scene.cube_colors, ep.scene.cube_poses(), ep.scene.cube_yaw, finals, strict=True
            )
        ],  # fmt: skip
        "plates": [
            {"color": c, "color_rgb": list(PALETTE[c]), "position": _r([*xy, PLATE_HEIGHT])}
            for c, xy in zip(ep.scene.plate_colors, ep.scene.plate_xy, strict=True)
        ],
        "legs": ep.scene.to_dict()["legs"],
        "cube_size_m": CUBE_SIZE,
        "plate_radius_m": PLATE_RADIUS,
        "plate_height_m": PLATE_HEIGHT,
        "duration_s": _r(ep.duration_ns * 1e-9),
        "start_t_ns": t0,
        "end_t_ns": t0 + ep.duration_ns,
        "gripper_events": [
            {
                "event": event,
                "command_width_m": GRIPPER_CLOSE_CMD if event == "close" else GRIPPER_OPEN_CMD,
                "stamp_t_s": _r(tick * DT),
                "t_ns": rx,
                "t_s": _r((rx - t0) * 1e-9, 9),
            }
            for event, tick, rx in events["transitions"]
        ],
        "grasp_contact_t_s": [_r(k * DT) for k in ep.attach_ticks],
        "stages": [{"stage": s, "start_s": _r(a * DT), "end_s": _r(b * DT)} for s, a, b in ep.stages],
        "tcp_waypoints": [
            {
                "name": w.name,
                "t_s": _r(w.tick * DT),
                "position": _r(w.oMtcp.translation),
                "quaternion_xyzw": _r(pin.Quaternion(w.oMtcp.rotation).coeffs()),
            }
            for w in ep.plan.waypoints
        ],
        "q_start": _r(ep.scene.q_start),
        "fk_max_error_m": float(f"{ep.fk_max_err:.3e}"),
        "message_counts": counts,
    }


# ---------------------------------------------------------------------------------------------
# Image encoding (the renderer is prowam_env.world.render)
# ---------------------------------------------------------------------------------------------


def encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------


def build_records(
    model: pin.Model, data: pin.Data, cam: Camera, ep: Episode | TaskEpisode, seed: int
) -> tuple[list[LogMessage], dict[str, Any]]:
    """All messages of an episode, sorted by receive time, and the gripper event times: the first
    close and the first open after it, and (``transitions``) every change of the command."""
    t0 = ep.start_t_ns
    end = ep.duration_ns
    jitter = {
        topic: np.random.default_rng(np.random.SeedSequence([seed, ep.index, 1 + i]))
        for i, (topic, _) in enumerate(TOPICS)
    }
    recs: list[LogMessage] = []
    # Joint states: every JOINT_EVERY-th 100 Hz tick (50 Hz), velocity from central finite
    # differences of the 100 Hz trajectory
    vel = np.gradient(ep.q, DT, axis=0)
    for k in range(0, ep.n_ticks + 1, JOINT_EVERY):
        stamp = t0 + k * TICK_NS
        rx = stamp + int(jitter["/joint_states"].integers(0, 2_000_001))
        msg = {
            "header": header(stamp, ""),
            "name": list(JOINT_NAMES),
            "position": [float(v) for v in ep.q[k]],
            "velocity": [float(v) for v in vel[k]],
            "effort": [],
        }
        recs.append(LogMessage(rx, "/joint_states", msg, k // JOINT_EVERY))
    # Joint command (action), 50 Hz like the joint states: the IK sample one 10 ms tick
    # ahead for the 7 arm joints, and the commanded gripper width
    for k in range(0, ep.n_ticks + 1, JOINT_EVERY):
        stamp = t0 + k * TICK_NS
        rx = stamp + int(jitter["/joint_command"].integers(0, 1_000_001))
        width = GRIPPER_CLOSE_CMD if ep.closed(k) else GRIPPER_OPEN_CMD
        target = [*ep.q[min(k + 1, ep.n_ticks), :7], width]
        recs.append(LogMessage(rx, "/joint_command", f64_array(target), k // JOINT_EVERY))
    # Gripper command: 10 Hz, commanded width
    close_rx: list[int] = []
    open_rx: list[int] = []
    transitions: list[tuple[str, int, int]] = []  # (close | open, stamp tick, receive time)
    step = GRIPPER_PERIOD_NS // TICK_NS
    for j, k in enumerate(range(0, ep.n_ticks + 1, step)):
        stamp = t0 + k * TICK_NS
        rx = stamp + int(jitter["/gripper/command"].integers(0, 1_000_001))
        closed = ep.closed(k)
        width = GRIPPER_CLOSE_CMD if closed else GRIPPER_OPEN_CMD
        if k > 0 and closed != ep.closed(k - step):
            transitions.append(("close" if closed else "open", k, rx))
        (close_rx if closed else open_rx).append(rx)
        recs.append(LogMessage(rx, "/gripper/command", f64_array([width]), j))
    # Camera: 15 Hz exposures, 25-35 ms transport latency
    cam_topic = "/camera/color/image_raw/compressed"
    j = 0
    while (t_rel := j * 10**9 // CAMERA_RATE_HZ) <= end:
        jpeg = encode_jpeg(ep.frame(model, data, cam, t_rel))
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
    events: dict[str, Any] = {"close_rx": close_rx[0], "open_rx": first_open_after[0], "transitions": transitions}
    return recs, events


FORMATS = ("ros1", "ros2_sqlite3", "mcap")  # output sub-folders, one log of every episode in each


def write_episode(out: Path, ep: Episode, recs: list[LogMessage], formats: Sequence[str] = FORMATS) -> None:
    """Write the same messages as ROS1 bag, ROS2 sqlite3 bag and MCAP (ros2msg, CDR), each if in ``formats``."""
    types = dict(TOPICS)
    meta = {"episode": f"{ep.index:03d}"}
    if "ros1" in formats:
        write_log(out / "ros1" / f"{ep.name}.bag", "ros1", types, recs, compression=COMPRESSION["ros1"])
    if "ros2_sqlite3" in formats:
        write_log(
            out / "ros2_sqlite3" / ep.name,
            "ros2-sqlite3",
            types,
            recs,
            metadata=meta,
            compression=COMPRESSION["ros2-sqlite3"],
        )
    if "mcap" in formats:
        write_log(out / "mcap" / f"{ep.name}.mcap", "mcap", types, recs, metadata=meta)


# ---------------------------------------------------------------------------------------------
# Ground truth and main
# ---------------------------------------------------------------------------------------------


def episode_ground_truth(ep: Episode, recs: list[LogMessage], events: dict[str, Any]) -> dict:
    t0 = ep.start_t_ns
    counts: dict[str, int] = {topic: 0 for topic, _ in TOPICS}
    for r in recs:
        counts[r.topic] += 1
    return {
        "name": ep.name,
        "index": ep.index,
        "instruction": ep.instruction,
        "cube_color": ep.scene.cube_color,
        "cube_color_rgb": list(PALETTE[ep.scene.cube_color]),
        "plate_color": ep.scene.plate_color,
        "plate_color_rgb": list(PALETTE[ep.scene.plate_color]),
        "cube_size_m": CUBE_SIZE,
        "cube_position": _r([*ep.scene.cube_xy, CUBE_SIZE / 2]),
        "cube_yaw": _r(ep.scene.cube_yaw),
        "cube_final_position": _r(ep.cube_final),
        "plate_position": _r([*ep.scene.plate_xy, PLATE_HEIGHT]),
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
        "q_start": _r(ep.scene.q_start),
        "fk_max_error_m": float(f"{ep.fk_max_err:.3e}"),
        "message_counts": counts,
    }


def clean_outputs(out: Path, formats: Sequence[str] = FORMATS) -> None:
    """Remove previously generated episodes (writers refuse to overwrite); make the ``formats`` folders."""
    for sub, pattern in (("ros1", "episode_*.bag"), ("mcap", "episode_*.mcap")):
        for p in sorted((out / sub).glob(pattern)):
            p.unlink()
    for p in sorted((out / "ros2_sqlite3").glob("episode_*")):
        shutil.rmtree(p)
    for sub in formats:
        (out / sub).mkdir(parents=True, exist_ok=True)


def generate(
    out: Path | str,
    episodes: int = 40,
    seed: int = 0,
    duration_scale: float = 1.0,
    verbose: bool = False,
    formats: Sequence[str] = FORMATS,
    task: str = "pickplace",
) -> dict[str, Any]:
    """Generate all episodes of ``task`` (``pickplace``, the committed sample, or one of
    ``prowam_env.tasks.TASKS``) into ``out`` in ``formats``; returns the ground-truth dict (also written)."""
    out = Path(out)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise ValueError(f"formats must be a non-empty subset of {FORMATS}, got {list(formats)}")
    if task not in ("pickplace", *TASKS):
        raise ValueError(f"task must be one of {['pickplace', *TASKS]}, got {task!r}")
    clean_outputs(out, formats)
    model, data = load_panda()
    cam = make_camera()
    gt_episodes = []
    for i in range(episodes):
        # Plan, solve IK, render and write one episode
        ep: Episode | TaskEpisode
        if task == "pickplace":
            ep = plan_episode(model, data, i, seed, duration_scale)
            simulate(model, data, ep)
        else:
            ep = plan_task_episode(model, data, task, i, seed, duration_scale)
            simulate_task(model, data, ep)
        recs, events = build_records(model, data, cam, ep, seed)
        write_episode(out, ep, recs, formats)
        if isinstance(ep, Episode):
            gt_episodes.append(episode_ground_truth(ep, recs, events))
        else:
            gt_episodes.append(task_ground_truth(ep, recs, events))
        if verbose:
            print(f"{ep.name}: {ep.duration_ns * 1e-9:.1f} s, {ep.instruction!r}, FK max error {ep.fk_max_err:.2e} m")
    gt = {
        "generator": "sample_data/generate.py",
        **({"task": task} if task != "pickplace" else {}),  # the committed sample's file predates tasks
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
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument(
        "--task",
        choices=("pickplace", *TASKS),
        default="pickplace",
        help="pickplace (the committed sample), or a multi-step task: roundtrip (prowam/RoundTrip-v0), "
        "stack (prowam/Stack-v0)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--duration-scale",
        type=float,
        default=1.0,
        help="scale the motion segments (tests use < 1 for speed)",
    )
    parser.add_argument(
        "--formats",
        default=",".join(FORMATS),
        help=f"comma-separated subset of {','.join(FORMATS)} (default: all; a training set needs only mcap)",
    )
    args = parser.parse_args(argv)
    formats = [f for f in args.formats.split(",") if f]
    if sorted(set(formats) - set(FORMATS)) or not formats:
        parser.error(f"--formats must be a non-empty subset of {','.join(FORMATS)}, got {args.formats!r}")
    generate(args.out, args.episodes, args.seed, args.duration_scale, verbose=True, formats=formats, task=args.task)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
