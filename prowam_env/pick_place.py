"""``prowam/PickPlace-v0``: the sample task as a gymnasium environment.

The world is :mod:`prowam_env.world`, the one ``sample_data/generate.py`` logs, so an episode
drawn with ``reset(seed=s, options={"index": i})`` is the generator's episode ``i`` under seed
``s`` (same colours, cube/plate poses and start posture) and renders to the same pixels.

Interface (the LeRobot dataset's, at its 15 fps)::

    action (8,)        7 arm joint targets (rad), then the commanded gripper width (m)
    observation dict   "observation.images.front"  uint8 (128, 128, 3) RGB
                       "observation.state"         float32 (9,) 7 arm + 2 finger joints (rad, m)
    info               "task" (the instruction), "stages" {grasp, transport, place} latched
                       booleans, "is_success", "held", "cube_position"

Dynamics, per control step of 1/15 s split into ``substeps`` ticks:

- arm: rate-limited first-order tracking, ``q += clip(gain * (q_cmd - q), +-v_max * dt)``, with
  v_max the URDF velocity limits; gain 1 is the generator's relation (the joint state reaches
  the command one tick later) whenever the command is within reach at the velocity limit;
- gripper: the width moves towards its (clamped) command at ``GRIPPER_SPEED``, stopped at the cube
  width while the cube is between the fingers (:func:`prowam_env.world.gripper_step`);
- grasp: closing (command < cube width) with the cube centre within ``grasp_tolerance_m`` of the
  TCP attaches the cube rigidly to the TCP once the fingers touch it;
- release: a command wider than the cube drops it at once, upright with its yaw kept, onto the
  plate if its centre is over the plate, else onto the table. No other contacts are simulated.

Stages latch in order (a stage counts only once the previous one has): grasp = held and lifted
``lift_height_m``; transport = held over the plate centre (``transport_xy_tolerance_m``) with its
bottom ``transport_clearance_m`` above the plate; place = released and resting on the plate
within ``place_xy_tolerance_m``. Place is success and terminates the episode; ``max_steps``
truncates it. The reward is the number of stages latched by the step (3 in all on success).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pinocchio as pin
from gymnasium import spaces

from prowam_data.constants import OBS_STATE
from prowam_env.errors import EnvError
from prowam_env.world import (
    CAMERA_KEY,
    CUBE_SIZE,
    FPS,
    GRIPPER_MAX_WIDTH,
    IMAGE_SIZE,
    PLATE_HEIGHT,
    PLATE_RADIUS,
    Plan,
    Scene,
    Timing,
    draw_episode,
    fk_tcp,
    gripper_step,
    load_panda,
    make_camera,
    plan_waypoints,
    render,
)

logger = logging.getLogger(__name__)

ENV_ID = "prowam/PickPlace-v0"
ACTION_DIM = 8  # 7 arm joint targets + gripper width command
STATE_DIM = 9  # 7 arm joints + 2 finger joints
STAGES = ("grasp", "transport", "place")
_CONTACT_EPS = 1e-9  # width tolerance for "the fingers touch the cube", m


@dataclass
class PickPlaceConfig:
    """Episode length, dynamics and the stage tests of :class:`PickPlaceEnv`."""

    # Episode.
    max_steps: int = 200  # truncation; ~1.5x the generator's longest episodes (<= 129 frames at 15 fps)
    scene_index: int = 0  # generator episode index drawn by reset(seed) when options has no "index"
    # Dynamics.
    substeps: int = 7  # physics ticks per 1/15 s step: dt = 9.5 ms, near the generator's 10 ms tick
    tracking_gain: float = 1.0  # fraction of the joint error closed per tick; 1 = the generator's relation
    joint_speed_scale: float = 1.0  # joint speed cap as a fraction of the URDF velocity limits
    # Grasp and stage tests.
    grasp_tolerance_m: float = 0.015  # cube centre to TCP distance within which closing grasps the cube
    lift_height_m: float = 0.05  # grasp: the held cube raised this far above its resting height
    transport_xy_tolerance_m: float = 0.03  # transport: held cube centre this close (horizontally) to the plate's
    transport_clearance_m: float = 0.02  # transport: ... and its bottom this far above the plate top
    place_xy_tolerance_m: float = 0.03  # place: released cube on the plate, centre this close to the plate's

    def __post_init__(self) -> None:
        for name in ("max_steps", "substeps"):
            if getattr(self, name) < 1:
                raise EnvError(f"PickPlaceConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.scene_index < 0:
            raise EnvError(f"PickPlaceConfig.scene_index must be >= 0, got {self.scene_index}")
        if not 0.0 < self.tracking_gain <= 1.0:
            raise EnvError(f"PickPlaceConfig.tracking_gain must be in (0, 1], got {self.tracking_gain}")
        for name in (
            "joint_speed_scale",
            "grasp_tolerance_m",
            "lift_height_m",
            "transport_xy_tolerance_m",
            "transport_clearance_m",
            "place_xy_tolerance_m",
        ):
            if not getattr(self, name) > 0.0:
                raise EnvError(f"PickPlaceConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.place_xy_tolerance_m > PLATE_RADIUS:
            raise EnvError(
                f"PickPlaceConfig.place_xy_tolerance_m = {self.place_xy_tolerance_m} exceeds the plate radius "
                f"{PLATE_RADIUS}: a cube placed there would rest on the table"
            )


def sample_world_spaces(model: pin.Model) -> tuple[spaces.Box, spaces.Dict]:
    """(action space, observation space) of the sample world's envs: 7 arm joint targets and the
    gripper width; the camera image and the 9 joints."""
    lower = model.lowerPositionLimit.astype(np.float32)
    upper = model.upperPositionLimit.astype(np.float32)
    action = spaces.Box(
        low=np.append(lower[:7], np.float32(0.0)), high=np.append(upper[:7], np.float32(GRIPPER_MAX_WIDTH)),
        dtype=np.float32,
    )  # fmt: skip
    observation = spaces.Dict(
        {
            CAMERA_KEY: spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
            OBS_STATE: spaces.Box(lower, upper, (STATE_DIM,), dtype=np.float32),
        }
    )
    return action, observation


def reset_index(options: dict[str, Any] | None, default: int) -> int:
    """The generator episode index of a reset: ``options["index"]`` (the only option), else ``default``."""
    options = dict(options or {})
    index = options.pop("index", default)
    if options:
        raise EnvError(f"unknown reset options {sorted(options)}; the only option is 'index'")
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
        raise EnvError(f"reset option 'index' must be an int >= 0, got {index!r}")
    return int(index)


def check_action(action: Any, space: spaces.Box) -> np.ndarray:
    """The action as float64 (8,), clamped to ``space`` (targets beyond the joint limits or the gripper
    range); a wrong shape or a non-finite value is refused."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise EnvError(f"action must be a numeric array of shape ({ACTION_DIM},), got {action!r}") from err
    if a.shape != (ACTION_DIM,):
        raise EnvError(
            f"action must have shape ({ACTION_DIM},): 7 arm joint targets (rad) then the gripper width "
            f"command (m); got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise EnvError(f"action must be finite, got {a.tolist()}")
    return np.clip(a, space.low, space.high)


def track_joints(model: pin.Model, q: np.ndarray, q_cmd: np.ndarray, gain: float, dq_max: np.ndarray) -> None:
    """One physics tick of the arm, in place: rate-limited first-order tracking of the joint targets."""
    dq = np.clip(gain * (q_cmd - q[:7]), -dq_max, dq_max)
    q[:7] = np.clip(q[:7] + dq, model.lowerPositionLimit[:7], model.upperPositionLimit[:7])


class PickPlaceEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """Pick the coloured cube and place it on the coloured plate (the sample task)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, config: PickPlaceConfig | None = None, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise EnvError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config if config is not None else PickPlaceConfig()
        self.render_mode = render_mode
        # One model, this env's own data
        self.model, self._data = load_panda()
        self.camera = make_camera()
        self.action_space, self.observation_space = sample_world_spaces(self.model)
        self._dt_s = 1.0 / (FPS * self.config.substeps)
        self._dq_max = self.model.velocityLimit[:7] * self.config.joint_speed_scale * self._dt_s
        # Episode state, set by reset()
        self.scene: Scene | None = None
        self.timing: Timing | None = None  # the generator's demonstration timing of this scene
        self.scene_seed: int | None = None
        self.scene_index: int | None = None
        self.steps = 0
        self._q = np.zeros(STATE_DIM)
        self._width = GRIPPER_MAX_WIDTH
        self._oMcube = pin.SE3.Identity()
        self._held = False
        self._tcp_M_cube = pin.SE3.Identity()
        self._stages = [False] * len(STAGES)
        self._frame = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)

    # -----------------------------------------------------------------------------------------
    # Gymnasium API
    # -----------------------------------------------------------------------------------------

    @property
    def task(self) -> str:
        """The instruction of the current episode."""
        return self._scene().instruction

    def demonstration(self, data: pin.Data, duration_scale: float = 1.0) -> Plan:
        """The generator's plan for the current scene (what :class:`~prowam_env.ScriptedExpert` retraces):
        closed from the ``grasp`` waypoint to the ``place`` waypoint."""
        scene = self._scene()
        assert self.timing is not None
        waypoints = plan_waypoints(self.model, data, scene, self.timing, duration_scale)
        ticks = {w.name: w.tick for w in waypoints}
        return Plan(waypoints, [(ticks["grasp"], ticks["place"])], ticks["end"])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a scene: the generator's episode ``options["index"]`` (default ``config.scene_index``)
        under ``seed``; without a seed, the scene seed comes from the env's ``np_random``."""
        super().reset(seed=seed)
        index = reset_index(options, self.config.scene_index)
        self.scene_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.scene_index = index
        self.scene, self.timing = draw_episode(self.scene_seed, self.scene_index)
        self.steps = 0
        self._width = GRIPPER_MAX_WIDTH
        self._q = np.concatenate([self.scene.q_start, [self._width / 2, self._width / 2]])
        self._oMcube = self.scene.cube_pose()
        self._held = False
        self._tcp_M_cube = pin.SE3.Identity()
        self._stages = [False] * len(STAGES)
        self._first_close_m: float | None = None  # TCP-to-cube distance when a close was first commanded
        self._frame = self._render_frame()
        return self._observation(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Track the 7 joint targets and the gripper width command for 1/15 s."""
        self._scene()
        a = check_action(action, self.action_space)
        if self._first_close_m is None and a[7] < CUBE_SIZE:  # a diagnostic: how far off the first grasp was
            tcp = fk_tcp(self.model, self._data, self._q)
            self._first_close_m = float(np.linalg.norm(tcp.actInv(self._oMcube.translation)))
        for _ in range(self.config.substeps):
            self._substep(a[:7], float(a[7]))
        self.steps += 1
        reward = float(self._latch_stages())
        terminated = self._stages[-1]
        truncated = not terminated and self.steps >= self.config.max_steps
        self._frame = self._render_frame()
        return self._observation(), reward, terminated, truncated, self._info()

    def hold_action(self) -> np.ndarray:
        """The command that keeps the robot where it is: the current arm joints and gripper width as targets
        (what a policy executes while its first chunk is being computed)."""
        self._scene()
        return np.concatenate([self._q[:7], [self._width]]).astype(np.float32)

    def render(self) -> np.ndarray:
        """The current RGB frame, uint8 (H, W, 3) (the observation's camera image)."""
        return self._frame.copy()

    # -----------------------------------------------------------------------------------------
    # Simulation
    # -----------------------------------------------------------------------------------------

    def _scene(self) -> Scene:
        if self.scene is None:
            raise EnvError("PickPlaceEnv: call reset() before step() or task")
        return self.scene

    def _substep(self, q_cmd: np.ndarray, width_cmd: float) -> None:
        model, data, cfg = self.model, self._data, self.config
        # Arm: rate-limited first-order tracking of the joint targets
        track_joints(model, self._q, q_cmd, cfg.tracking_gain, self._dq_max)
        oMtcp = fk_tcp(model, data, self._q)
        # Release: a command wider than the cube opens the fingers and drops it
        if self._held and width_cmd > CUBE_SIZE + _CONTACT_EPS:
            self._held = False
            self._drop_cube()
        # Gripper: stopped by the cube while it is between the (open enough) fingers
        tcp_to_cube = float(np.linalg.norm(oMtcp.actInv(self._oMcube.translation)))
        between = self._held or (tcp_to_cube <= cfg.grasp_tolerance_m and self._width >= CUBE_SIZE - _CONTACT_EPS)
        self._width = gripper_step(self._width, width_cmd, self._dt_s, min_width=CUBE_SIZE if between else 0.0)
        self._q[7:] = self._width / 2
        # Grasp: closing on the cube attaches it to the TCP once the fingers touch it
        if not self._held and between and width_cmd < CUBE_SIZE and self._width <= CUBE_SIZE + _CONTACT_EPS:
            self._held = True
            self._tcp_M_cube = oMtcp.actInv(self._oMcube)
            logger.debug("cube grasped at step %d", self.steps)
        if self._held:
            self._oMcube = oMtcp * self._tcp_M_cube

    def _drop_cube(self) -> None:
        """The released cube falls upright (its yaw kept) onto the plate or the table."""
        p = self._oMcube.translation.copy()
        R = self._oMcube.rotation
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        on_plate = np.linalg.norm(p[:2] - self._scene().plate_xy) < PLATE_RADIUS
        p[2] = (PLATE_HEIGHT if on_plate else 0.0) + CUBE_SIZE / 2
        self._oMcube = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, yaw), p)
        logger.debug("cube released at step %d onto the %s", self.steps, "plate" if on_plate else "table")

    def _stage_tests(self) -> tuple[bool, bool, bool]:
        cfg = self.config
        p = self._oMcube.translation
        d_plate = float(np.linalg.norm(p[:2] - self._scene().plate_xy))
        bottom = float(p[2]) - CUBE_SIZE / 2
        grasp = self._held and bottom >= cfg.lift_height_m
        transport = (
            self._held
            and d_plate <= cfg.transport_xy_tolerance_m
            and bottom >= PLATE_HEIGHT + cfg.transport_clearance_m
        )
        place = not self._held and d_plate <= cfg.place_xy_tolerance_m and abs(bottom - PLATE_HEIGHT) < 1e-6
        return grasp, transport, place

    def _latch_stages(self) -> int:
        """Latch the stages whose test holds and whose predecessor has latched; count the new ones."""
        new = 0
        for i, ok in enumerate(self._stage_tests()):
            if ok and not self._stages[i] and (i == 0 or self._stages[i - 1]):
                self._stages[i] = True
                new += 1
                logger.debug("stage %s latched at step %d", STAGES[i], self.steps)
        return new

    def _render_frame(self) -> np.ndarray:
        return render(self.model, self._data, self.camera, self._scene(), self._q, self._oMcube)

    def _observation(self) -> dict[str, np.ndarray]:
        return {CAMERA_KEY: self._frame.copy(), OBS_STATE: self._q.astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "stages": dict(zip(STAGES, self._stages, strict=True)),
            "is_success": self._stages[-1],
            "held": self._held,
            "cube_position": self._oMcube.translation.copy(),
            "first_close_tcp_to_cube_m": self._first_close_m,  # None until the gripper is first told to close
            "scene_seed": self.scene_seed,
            "scene_index": self.scene_index,
        }
