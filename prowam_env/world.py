"""The pick-and-place world shared by the sample-data generator and the gymnasium environment.

One Franka Panda (Pinocchio model from example-robot-data, TCP frame ``panda_hand_tcp``) on a
table at z = 0, one coloured cube and one coloured plate, a fixed pinhole camera drawn by a plain
OpenCV painter's-algorithm renderer. This module owns:

- the constants (robot, time base, scene geometry, gripper, palette, camera);
- the scene distribution (:func:`draw_episode`: colours, cube/plate poses, start posture and the
  demonstration timing, drawn exactly as ``sample_data/generate.py`` draws them);
- the scripted planner's pieces (:func:`plan_waypoints`, :func:`tcp_path`, :func:`solve_ik`);
- the gripper model (:func:`gripper_step`) and the renderer (:class:`Camera`, :func:`render`).

``sample_data/generate.py`` imports everything from here, so the logged episodes and
:class:`prowam_env.PickPlaceEnv` see the same world, pixel for pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pinocchio as pin

from prowam_data.constants import OBS_IMAGES_PREFIX
from prowam_data.kinematics import ROBOTS, load_robot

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

TICK_NS = 10_000_000  # 100 Hz control / joint-state clock
GRIPPER_PERIOD_NS = 100_000_000  # 10 Hz
DT = TICK_NS * 1e-9
FPS = 15  # camera rate = dataset fps (sample_data/mapping.toml) = environment control rate

CUBE_SIZE = 0.05
PLATE_RADIUS = 0.07
PLATE_HEIGHT = 0.012
GRIPPER_OPEN_CMD = 0.08
GRIPPER_CLOSE_CMD = 0.0
GRIPPER_MAX_WIDTH = 0.08
GRIPPER_SPEED = 0.1  # width change, m/s
HOVER_HEIGHT = 0.15  # TCP height above the grasp/place height for pre-grasp and lift

# Scene distribution (uniform ranges); the generator's draws, in its order, use these values.
WORKSPACE_X = (0.35, 0.6)  # cube and plate centre x, m
WORKSPACE_Y = (-0.25, 0.25)  # cube and plate centre y, m
MIN_CUBE_PLATE_DISTANCE = 0.18  # rejection sampling of the (cube, plate) centres, m
CUBE_YAW_RANGE = (-np.pi / 4, np.pi / 4)
PLATE_YAW_RANGE = (-np.pi / 6, np.pi / 6)  # yaw of the TCP over the plate (the plate is round)
Q_START_NOISE = 0.1  # start posture: Q_READY + U(-noise, noise) per arm joint, rad
SPEED_RANGE = (0.22, 0.38)  # mean Cartesian speed of the transit moves, m/s
HOVER_S_RANGE = (0.2, 0.8)  # pause above the cube, s
MOVE_S_RANGE = (0.6, 0.8)  # duration of the grasp, lift, place and retreat moves, s

IMAGE_SIZE = 128
SUPERSAMPLE = 4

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
CAMERA_FRAME_ID = "camera_color_optical_frame"
CAMERA_KEY = OBS_IMAGES_PREFIX + "front"  # the camera's feature in sample_data/mapping.toml


def round_floats(x: Any, nd: int = 6) -> Any:
    """Round floats (recursively) for a tidy, stable JSON."""
    if isinstance(x, np.ndarray):
        return [round_floats(v, nd) for v in x.tolist()]
    if isinstance(x, list | tuple):
        return [round_floats(v, nd) for v in x]
    if isinstance(x, float | np.floating):
        return round(float(x), nd)
    return x


def instruction(cube_color: str, plate_color: str) -> str:
    """The task string of a scene."""
    return f"pick up the {cube_color} cube and place it on the {plate_color} plate"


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
# Scene distribution
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Scene:
    """The initial state of one episode: object colours, cube and plate poses, arm posture."""

    cube_color: str
    plate_color: str
    cube_xy: np.ndarray  # (2,) cube centre on the table, m
    cube_yaw: float  # rad
    plate_xy: np.ndarray  # (2,) plate centre, m
    plate_yaw: float  # TCP yaw for the place move, rad (the plate itself is round)
    q_start: np.ndarray  # (7,) initial arm joints, rad; the gripper starts open

    @property
    def instruction(self) -> str:
        return instruction(self.cube_color, self.plate_color)

    def cube_pose(self) -> pin.SE3:
        """Initial cube placement (resting on the table)."""
        return pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, self.cube_yaw), np.array([*self.cube_xy, CUBE_SIZE / 2]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "cube_color": self.cube_color,
            "plate_color": self.plate_color,
            "cube_xy": self.cube_xy.tolist(),
            "cube_yaw": self.cube_yaw,
            "plate_xy": self.plate_xy.tolist(),
            "plate_yaw": self.plate_yaw,
            "q_start": self.q_start.tolist(),
        }


@dataclass(frozen=True)
class Timing:
    """The demonstration's random timing (the scripted planner's only other random inputs)."""

    speed: float  # mean Cartesian speed of the transit moves, m/s
    hover_s: float
    grasp_s: float
    lift_s: float
    place_s: float
    retreat_s: float


def colour_pair(seed: int, index: int) -> tuple[str, str]:
    """(cube, plate) colours of episode ``index``: all ordered pairs, shuffled once per seed."""
    pairs = [(c, p) for c in PALETTE_NAMES for p in PALETTE_NAMES if c != p]
    order = np.random.default_rng(np.random.SeedSequence([seed])).permutation(len(pairs))
    return pairs[int(order[index % len(pairs)])]


def sample_scene(rng: np.random.Generator, cube_color: str, plate_color: str) -> Scene:
    """Draw cube/plate centres (rejection-sampled apart), yaws and the start posture."""
    while True:
        cube_xy = np.array([rng.uniform(*WORKSPACE_X), rng.uniform(*WORKSPACE_Y)])
        plate_xy = np.array([rng.uniform(*WORKSPACE_X), rng.uniform(*WORKSPACE_Y)])
        if np.linalg.norm(cube_xy - plate_xy) >= MIN_CUBE_PLATE_DISTANCE:
            break
    cube_yaw = float(rng.uniform(*CUBE_YAW_RANGE))
    plate_yaw = float(rng.uniform(*PLATE_YAW_RANGE))
    q_start = Q_READY + rng.uniform(-Q_START_NOISE, Q_START_NOISE, 7)
    return Scene(cube_color, plate_color, cube_xy, cube_yaw, plate_xy, plate_yaw, q_start)


def sample_timing(rng: np.random.Generator) -> Timing:
    """Draw the transit speed and the hover/move durations, in the generator's order."""
    speed = float(rng.uniform(*SPEED_RANGE))
    hover_s = float(rng.uniform(*HOVER_S_RANGE))
    grasp_s, lift_s, place_s, retreat_s = (float(rng.uniform(*MOVE_S_RANGE)) for _ in range(4))
    return Timing(speed, hover_s, grasp_s, lift_s, place_s, retreat_s)


def draw_episode(seed: int, index: int) -> tuple[Scene, Timing]:
    """Scene and timing of the generator's episode ``index`` under ``seed`` (deterministic)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 0]))
    scene = sample_scene(rng, *colour_pair(seed, index))
    return scene, sample_timing(rng)


# ---------------------------------------------------------------------------------------------
# Scripted planner
# ---------------------------------------------------------------------------------------------


@dataclass
class Waypoint:
    name: str
    tick: int  # index of the 100 Hz sample at which this pose is reached
    oMtcp: pin.SE3


@dataclass(frozen=True)
class Plan:
    """A demonstration: the TCP waypoints, the gripper's closed intervals [close, open) in 100 Hz
    ticks, one per leg, and the tick of the last waypoint."""

    waypoints: list[Waypoint]
    closed: list[tuple[int, int]]
    end_tick: int

    def closed_at(self, tick: float) -> bool:
        """Is the gripper commanded closed at ``tick``?"""
        return any(a <= tick < b for a, b in self.closed)


def topdown(p: np.ndarray, yaw: float) -> pin.SE3:
    """TCP placement with the gripper pointing down (z towards -z world), rotated by yaw."""
    R_down = np.diag([1.0, -1.0, -1.0])
    return pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw) @ R_down, np.asarray(p, dtype=float))


def ticks(duration_s: float, scale: float = 1.0, minimum_s: float = 0.2) -> int:
    """Round a duration to a multiple of 0.1 s (so gripper events fall on 10 Hz ticks)."""
    tenths = max(round(duration_s * scale * 10.0), round(minimum_s * 10.0))
    return int(tenths) * (GRIPPER_PERIOD_NS // TICK_NS)


def plan_waypoints(
    model: pin.Model, data: pin.Data, scene: Scene, timing: Timing, duration_scale: float = 1.0
) -> list[Waypoint]:
    """The TCP waypoint schedule: start, pre-grasp, hover, grasp, closed, lift, above_plate, place,
    released, retreat, end. The gripper closes at ``grasp`` and opens at ``place``."""
    # Key TCP poses: start, pre-grasp, grasp, lift, above plate, place, retreat
    q9 = np.concatenate([scene.q_start, [0.04, 0.04]])
    oM_start = fk_tcp(model, data, q9)
    z_grasp = CUBE_SIZE / 2
    z_place = PLATE_HEIGHT + CUBE_SIZE / 2
    p_pre = np.array([*scene.cube_xy, z_grasp + HOVER_HEIGHT])
    p_grasp = np.array([*scene.cube_xy, z_grasp])
    p_above = np.array([*scene.plate_xy, z_place + HOVER_HEIGHT])
    p_place = np.array([*scene.plate_xy, z_place])
    d_reach = float(np.linalg.norm(p_pre - oM_start.translation))
    d_transport = float(np.linalg.norm(p_above - p_pre))
    cube_yaw, plate_yaw, speed = scene.cube_yaw, scene.plate_yaw, timing.speed

    # Segment durations (ticks); hold segments are not scaled so the gripper can act
    s = duration_scale
    segments: list[tuple[str, int, pin.SE3]] = [
        ("settle", ticks(0.2, s), oM_start),
        ("pre_grasp", ticks(max(1.2, d_reach / speed), s), topdown(p_pre, cube_yaw)),
        ("hover", ticks(timing.hover_s, s), topdown(p_pre, cube_yaw)),
        ("grasp", ticks(timing.grasp_s, s), topdown(p_grasp, cube_yaw)),
        ("closed", ticks(0.5), topdown(p_grasp, cube_yaw)),
        ("lift", ticks(timing.lift_s, s), topdown(p_pre, cube_yaw)),
        ("above_plate", ticks(max(1.0, d_transport / speed), s), topdown(p_above, plate_yaw)),
        ("place", ticks(timing.place_s, s), topdown(p_place, plate_yaw)),
        ("released", ticks(0.4), topdown(p_place, plate_yaw)),
        ("retreat", ticks(timing.retreat_s, s), topdown(p_above, plate_yaw)),
        ("end", ticks(0.2, s), topdown(p_above, plate_yaw)),
    ]
    waypoints = [Waypoint("start", 0, oM_start)]
    tick = 0
    for name, n, oM in segments:
        tick += n
        waypoints.append(Waypoint(name, tick, oM))
    return waypoints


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


def gripper_step(width: float, cmd: float, dt_s: float, min_width: float = 0.0) -> float:
    """Gripper width after ``dt_s``: moves at GRIPPER_SPEED towards the (clamped) command, never
    below ``min_width`` (CUBE_SIZE while the cube is between the fingers)."""
    target = min(max(cmd, 0.0), GRIPPER_MAX_WIDTH)
    target = max(target, min_width)
    step = GRIPPER_SPEED * dt_s
    return width + float(np.clip(target - width, -step, step))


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
            "position": round_floats(self.oMc.translation),
            "look_at": round_floats(CAMERA_LOOK_AT),
            "T_world_camera": [round_floats(row) for row in T],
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


def render(model: pin.Model, data: pin.Data, cam: Camera, scene: Scene, q: np.ndarray, oMcube: pin.SE3) -> np.ndarray:
    """Render one RGB frame (uint8, HxWx3) of ``scene`` with the arm at ``q`` (9,) and the cube at ``oMcube``."""
    return render_objects(model, data, cam, [(scene.plate_xy, scene.plate_color)], [(oMcube, scene.cube_color)], q)


def support_height(
    xy: np.ndarray, plates: Sequence[np.ndarray], cube_tops: Sequence[tuple[np.ndarray, float]]
) -> float:
    """Height of what a cube centred at ``xy`` rests on: the highest cube top under it (``cube_tops``:
    (centre xy, top z) of the other cubes, a cube being under it when the centres are within half a
    cube width), else a plate it is over, else the table (0)."""
    under = [top for c_xy, top in cube_tops if np.linalg.norm(np.asarray(xy) - c_xy) < CUBE_SIZE / 2]
    if under:
        return float(max(under))
    return PLATE_HEIGHT if any(np.linalg.norm(np.asarray(xy) - p) < PLATE_RADIUS for p in plates) else 0.0


def dropped(oMcube: pin.SE3, plates: Sequence[np.ndarray], others: Sequence[pin.SE3]) -> pin.SE3:
    """Where a released cube comes to rest: upright, its yaw kept, on the highest support under its
    centre (one of the ``others`` cubes, a plate, the table)."""
    p = oMcube.translation.copy()
    tops = [(c.translation[:2], float(c.translation[2]) + CUBE_SIZE / 2) for c in others]
    p[2] = support_height(p[:2], plates, tops) + CUBE_SIZE / 2
    yaw = float(np.arctan2(oMcube.rotation[1, 0], oMcube.rotation[0, 0]))
    return pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw), p)


def render_objects(
    model: pin.Model,
    data: pin.Data,
    cam: Camera,
    plates: Sequence[tuple[np.ndarray, str]],
    cubes: Sequence[tuple[pin.SE3, str]],
    q: np.ndarray,
) -> np.ndarray:
    """Render one RGB frame (uint8, HxWx3): ``plates`` ((2,) centre, colour name), ``cubes`` (placement,
    colour name) and the arm at ``q`` (9,). One plate and one cube draw exactly as :func:`render`."""
    cv = Canvas(cam)
    # Table top and its front/side faces
    x0, x1, y0, y1, th = -0.45, 0.95, -0.65, 0.65, 0.04
    top = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
    cv.polygon_now(top, TABLE_RGB)
    front = np.array([[x1, y0, 0], [x1, y1, 0], [x1, y1, -th], [x1, y0, -th]], float)
    side = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y0, -th], [x0, y0, -th]], float)
    cv.polygon_now(front, _scale(TABLE_RGB, 0.7))
    cv.polygon_now(side, _scale(TABLE_RGB, 0.55))
    # Plates: darker rim (cylinder side) then the top ellipse, in the plate colour
    ang = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    for plate_xy, plate_color in plates:
        circ = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)]) * PLATE_RADIUS
        circ[:, :2] += plate_xy
        plate_rgb = PALETTE[plate_color]
        cv.polygon_now(circ + [0, 0, 0.0005], _scale(plate_rgb, 0.6))
        cv.polygon_now(circ + [0, 0, PLATE_HEIGHT], plate_rgb)
        rim = circ * [0.8, 0.8, 1] + [*(0.2 * np.asarray(plate_xy)), PLATE_HEIGHT + 0.0005]
        cv.polygon_now(rim, _scale(plate_rgb, 0.88))
    plate_centres = [np.asarray(xy) for xy, _ in plates]
    # Cube shadows on the plate or table (when lifted off its support) for depth perception
    for i, (oMcube, _) in enumerate(cubes):
        p = oMcube.translation
        others = [(c.translation[:2], float(c.translation[2]) + CUBE_SIZE / 2) for j, (c, _) in enumerate(cubes)
                  if j != i and c.translation[2] < p[2]]  # fmt: skip
        if p[2] <= support_height(p[:2], plate_centres, others) + CUBE_SIZE / 2 + 0.003:
            continue
        over = [k for k, c in enumerate(plate_centres) if np.linalg.norm(p[:2] - c) < PLATE_RADIUS]
        foot = box_corners(oMcube, CUBE_SIZE)[:4].copy()
        foot[:, 2] = (PLATE_HEIGHT if over else 0.0) + 0.0008
        foot = foot[[0, 1, 3, 2]]
        shadow_base = PALETTE[plates[over[0]][1]] if over else TABLE_RGB
        cv.polygon_now(foot, _scale(shadow_base, 0.65))
    # Cubes: visible faces, shaded in the cube colour
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    cam_pos = cam.oMc.translation
    for oMcube, cube_color in cubes:
        corners = box_corners(oMcube, CUBE_SIZE)
        cube_rgb = PALETTE[cube_color]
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
