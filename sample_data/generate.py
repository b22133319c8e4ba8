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

Usage::

    python sample_data/generate.py [--out sample_data] [--episodes 40] [--seed 0]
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

from prowam_data.readers.logwriter import LogMessage, f64_array, header, write_log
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
    Scene,
    Waypoint,
    draw_episode,
    fk_tcp,
    gripper_step,
    load_panda,
    make_camera,
    plan_waypoints,
    render,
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


def simulate(model: pin.Model, data: pin.Data, ep: Episode) -> None:
    """IK along the TCP path, gripper dynamics, cube attachment; checks FK < 1 mm."""
    n = ep.n_ticks + 1
    q = np.zeros((n, 9))
    q_arm = np.concatenate([ep.scene.q_start, [0.0, 0.0]])
    width = GRIPPER_MAX_WIDTH
    fid = model.getFrameId(EE_FRAME)
    max_err = 0.0
    for k in range(n):
        # Gripper: the width moves at finite speed towards the last command, blocked by the cube
        if k > 0:
            closing = ep.close_tick <= k - 1 < ep.open_tick
            cmd = GRIPPER_CLOSE_CMD if closing else GRIPPER_OPEN_CMD
            width = gripper_step(width, cmd, DT, min_width=CUBE_SIZE if closing else 0.0)
            if abs(width - CUBE_SIZE) < 1e-9 and ep.attach_tick < 0 and k - 1 >= ep.close_tick:
                ep.attach_tick = k
        # Arm: CLIK warm-started from the previous solution
        oMdes = tcp_path(ep.waypoints, k)
        q_arm = solve_ik(model, data, oMdes, q_arm, ep.scene.q_start)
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
        width = GRIPPER_CLOSE_CMD if ep.close_tick <= k < ep.open_tick else GRIPPER_OPEN_CMD
        target = [*ep.q[min(k + 1, ep.n_ticks), :7], width]
        recs.append(LogMessage(rx, "/joint_command", f64_array(target), k // JOINT_EVERY))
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
        jpeg = encode_jpeg(render(model, data, cam, ep.scene, q, oMcube))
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
) -> dict[str, Any]:
    """Generate all episodes into ``out`` in ``formats``; returns the ground-truth dict (also written)."""
    out = Path(out)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise ValueError(f"formats must be a non-empty subset of {FORMATS}, got {list(formats)}")
    clean_outputs(out, formats)
    model, data = load_panda()
    cam = make_camera()
    gt_episodes = []
    for i in range(episodes):
        # Plan, solve IK, render and write one episode
        ep = plan_episode(model, data, i, seed, duration_scale)
        simulate(model, data, ep)
        recs, events = build_records(model, data, cam, ep, seed)
        write_episode(out, ep, recs, formats)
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
    parser.add_argument("--episodes", type=int, default=40)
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
    generate(args.out, args.episodes, args.seed, args.duration_scale, verbose=True, formats=formats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
