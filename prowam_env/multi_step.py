"""``prowam/RoundTrip-v0`` and ``prowam/Stack-v0``: the multi-step tasks as gymnasium environments.

Scenes come from :func:`prowam_env.tasks.draw_task_episode`, the generator's draws
(``sample_data/generate.py --task roundtrip|stack``): ``reset(seed=s, options={"index": i})`` is
the generator's episode ``i`` under seed ``s``. Observation, action, rate and dynamics are those of
``prowam/PickPlace-v0`` (:mod:`prowam_env.pick_place`), with several cubes and plates:

- grasp: closing with a cube's centre within ``grasp_tolerance_m`` of the TCP attaches that cube
  once the fingers touch it;
- release: a command wider than the cube drops the held cube upright (yaw kept) onto the highest
  support under its centre: another cube (centres within half a cube width), a plate, the table.

Stages, per leg k of the task (1-based), latch in order: ``grasp_k`` = the leg's cube held and
lifted ``lift_height_m`` above where it rested; ``transport_k`` = held over the target's centre
(``transport_xy_tolerance_m``) with its bottom ``transport_clearance_m`` above the target's top;
``place_k`` = released and resting on the target's top, its centre within
``place_xy_tolerance_m`` of the target's (on a cube: within half a cube width, or it falls beside). Then ``rest``: the
last leg's cube not grasped again for ``rest_steps`` steps after its place. ``rest`` is success and
terminates the episode; grasping a cube after the last place ends it as a failure (``regrasped``
in ``info``): on the round trip the last pose is the first pre-grasp pose, and only the history
says whether to grasp. ``max_steps`` truncates. The reward is the number of stages latched by the step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pinocchio as pin

from prowam_data.constants import OBS_STATE
from prowam_env.errors import EnvError
from prowam_env.pick_place import STATE_DIM, check_action, reset_index, sample_world_spaces, track_joints
from prowam_env.tasks import N_LEGS, TASKS, TaskScene, TaskTiming, draw_task_episode, plan_task
from prowam_env.world import (
    CAMERA_KEY,
    CUBE_SIZE,
    FPS,
    GRIPPER_MAX_WIDTH,
    IMAGE_SIZE,
    PLATE_HEIGHT,
    PLATE_RADIUS,
    Plan,
    dropped,
    fk_tcp,
    gripper_step,
    load_panda,
    make_camera,
    render_objects,
)

logger = logging.getLogger(__name__)

ENV_IDS = {"roundtrip": "prowam/RoundTrip-v0", "stack": "prowam/Stack-v0"}
_CONTACT_EPS = 1e-9  # width tolerance for "the fingers touch the cube", m


def stage_names(n_legs: int) -> tuple[str, ...]:
    """grasp_1, transport_1, place_1, ..., place_n, rest."""
    return (*(f"{s}_{k}" for k in range(1, n_legs + 1) for s in ("grasp", "transport", "place")), "rest")


@dataclass
class MultiStepConfig:
    """Task, episode length, dynamics and the stage tests of :class:`MultiStepEnv`."""

    task: str = "roundtrip"  # roundtrip | stack
    # Episode.
    max_steps: int = 500  # truncation; ~1.4x the longest of 100 generator episodes of either task (364 frames)
    scene_index: int = 0  # generator episode index drawn by reset(seed) when options has no "index"
    rest_steps: int = 15  # rest: steps after the last place with no new grasp (1 s at 15 fps)
    # Dynamics (as PickPlaceConfig).
    substeps: int = 7  # physics ticks per 1/15 s step
    tracking_gain: float = 1.0  # fraction of the joint error closed per tick
    joint_speed_scale: float = 1.0  # joint speed cap as a fraction of the URDF velocity limits
    # Grasp and stage tests.
    grasp_tolerance_m: float = 0.015  # cube centre to TCP distance within which closing grasps it
    lift_height_m: float = 0.05  # grasp_k: the held cube raised this far above where it rested
    transport_xy_tolerance_m: float = 0.03  # transport_k: held cube centre this close to the target's
    transport_clearance_m: float = 0.02  # transport_k: ... and its bottom this far above the target's top
    place_xy_tolerance_m: float = 0.03  # place_k: released on the target, centre this close to the target's

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise EnvError(f"MultiStepConfig.task must be one of {list(TASKS)}, got {self.task!r}")
        for name in ("max_steps", "substeps", "rest_steps"):
            if getattr(self, name) < 1:
                raise EnvError(f"MultiStepConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.scene_index < 0:
            raise EnvError(f"MultiStepConfig.scene_index must be >= 0, got {self.scene_index}")
        if not 0.0 < self.tracking_gain <= 1.0:
            raise EnvError(f"MultiStepConfig.tracking_gain must be in (0, 1], got {self.tracking_gain}")
        for name in ("joint_speed_scale", "grasp_tolerance_m", "lift_height_m", "transport_xy_tolerance_m",
                     "transport_clearance_m", "place_xy_tolerance_m"):  # fmt: skip
            if not getattr(self, name) > 0.0:
                raise EnvError(f"MultiStepConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.place_xy_tolerance_m > PLATE_RADIUS:
            raise EnvError(
                f"MultiStepConfig.place_xy_tolerance_m = {self.place_xy_tolerance_m} exceeds the plate radius "
                f"{PLATE_RADIUS}: a cube placed there would rest on the table"
            )


class MultiStepEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """A chain of pick-and-place legs in the sample world (``MultiStepConfig.task``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, config: MultiStepConfig | None = None, render_mode: str | None = None, **overrides: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise EnvError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if config is not None and overrides:
            raise EnvError(f"pass a MultiStepConfig or its fields, not both (got {sorted(overrides)})")
        try:
            self.config = config if config is not None else MultiStepConfig(**overrides)
        except TypeError as err:
            raise EnvError(f"MultiStepEnv: {err}") from err
        self.render_mode = render_mode
        self.model, self._data = load_panda()  # one model, this env's own data
        self.camera = make_camera()
        self.action_space, self.observation_space = sample_world_spaces(self.model)
        self._dt_s = 1.0 / (FPS * self.config.substeps)
        self._dq_max = self.model.velocityLimit[:7] * self.config.joint_speed_scale * self._dt_s
        self.stages = stage_names(N_LEGS)
        self.scene: TaskScene | None = None
        self.timing: TaskTiming | None = None  # the generator's demonstration timing of this scene
        self.scene_seed: int | None = None
        self.scene_index: int | None = None
        self.steps = 0
        self._q = np.zeros(STATE_DIM)
        self._width = GRIPPER_MAX_WIDTH
        self._cubes: list[pin.SE3] = []
        self._held: int | None = None  # index of the held cube
        self._tcp_M_cube = pin.SE3.Identity()
        self._rest_bottom: list[float] = []  # per cube: its bottom height when last at rest
        self._latched = [False] * len(self.stages)
        self._last_place_step: int | None = None
        self._regrasped = False
        self._first_close_m: float | None = None
        self._frame = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)

    # -----------------------------------------------------------------------------------------
    # Gymnasium API
    # -----------------------------------------------------------------------------------------

    @property
    def task(self) -> str:
        """The instruction of the current episode."""
        return self._scene().instruction

    def demonstration(self, data: pin.Data, duration_scale: float = 1.0) -> Plan:
        """The generator's plan for the current scene (what :class:`~prowam_env.ScriptedExpert` retraces)."""
        scene = self._scene()
        assert self.timing is not None
        return plan_task(self.model, data, scene, self.timing, duration_scale)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a scene: the generator's episode ``options["index"]`` (default ``config.scene_index``)
        under ``seed``; without a seed, the scene seed comes from the env's ``np_random``."""
        super().reset(seed=seed)
        index = reset_index(options, self.config.scene_index)
        self.scene_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.scene_index = index
        self.scene, self.timing = draw_task_episode(self.config.task, self.scene_seed, self.scene_index)
        self.steps = 0
        self._width = GRIPPER_MAX_WIDTH
        self._q = np.concatenate([self.scene.q_start, [self._width / 2, self._width / 2]])
        self._cubes = self.scene.cube_poses()
        self._rest_bottom = [float(c.translation[2]) - CUBE_SIZE / 2 for c in self._cubes]
        self._held = None
        self._tcp_M_cube = pin.SE3.Identity()
        self._latched = [False] * len(self.stages)
        self._last_place_step = None
        self._regrasped = False
        self._first_close_m = None
        self._frame = self._render_frame()
        return self._observation(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Track the 7 joint targets and the gripper width command for 1/15 s."""
        scene = self._scene()
        a = check_action(action, self.action_space)
        if self._first_close_m is None and a[7] < CUBE_SIZE:  # how far off the first grasp was
            tcp = fk_tcp(self.model, self._data, self._q)
            first = self._cubes[scene.legs[0].cube]
            self._first_close_m = float(np.linalg.norm(tcp.actInv(first.translation)))
        for _ in range(self.config.substeps):
            self._substep(a[:7], float(a[7]))
        self.steps += 1
        reward = float(self._latch_stages())
        success = self._latched[-1]
        terminated = success or self._regrasped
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

    def _scene(self) -> TaskScene:
        if self.scene is None:
            raise EnvError("MultiStepEnv: call reset() before step() or task")
        return self.scene

    def _substep(self, q_cmd: np.ndarray, width_cmd: float) -> None:
        model, data, cfg = self.model, self._data, self.config
        track_joints(model, self._q, q_cmd, cfg.tracking_gain, self._dq_max)
        oMtcp = fk_tcp(model, data, self._q)
        if self._held is not None and width_cmd > CUBE_SIZE + _CONTACT_EPS:
            self._drop_cube(self._held)
            self._held = None
        # The cube between the fingers: the held one, else the nearest within the grasp tolerance
        near = self._held
        if near is None and self._width >= CUBE_SIZE - _CONTACT_EPS:
            d = [float(np.linalg.norm(oMtcp.actInv(c.translation))) for c in self._cubes]
            k = int(np.argmin(d))
            near = k if d[k] <= cfg.grasp_tolerance_m else None
        self._width = gripper_step(self._width, width_cmd, self._dt_s, min_width=CUBE_SIZE if near is not None else 0.0)
        self._q[7:] = self._width / 2
        if (
            self._held is None
            and near is not None
            and width_cmd < CUBE_SIZE
            and self._width <= CUBE_SIZE + _CONTACT_EPS
        ):
            self._held = near
            self._tcp_M_cube = oMtcp.actInv(self._cubes[near])
            if self._last_place_step is not None:
                self._regrasped = True  # a grasp after the task's last place
            logger.debug("cube %d grasped at step %d", near, self.steps)
        if self._held is not None:
            self._cubes[self._held] = oMtcp * self._tcp_M_cube

    def _drop_cube(self, i: int) -> None:
        """The released cube falls upright (its yaw kept) onto the highest support under its centre."""
        others = [c for j, c in enumerate(self._cubes) if j != i]
        self._cubes[i] = dropped(self._cubes[i], list(self._scene().plate_xy), others)
        p = self._cubes[i].translation
        self._rest_bottom[i] = float(p[2]) - CUBE_SIZE / 2
        logger.debug("cube %d released at step %d at height %.3f m", i, self.steps, p[2])

    def _target(self, k: int) -> tuple[np.ndarray, float]:
        """(centre xy, top height) of leg ``k``'s target now."""
        leg = self._scene().legs[k]
        if leg.onto_cube:
            c = self._cubes[leg.target].translation
            return c[:2], float(c[2]) + CUBE_SIZE / 2
        return self._scene().plate_xy[leg.target], PLATE_HEIGHT

    def _stage_tests(self) -> list[bool]:
        cfg, scene = self.config, self._scene()
        tests: list[bool] = []
        for k, leg in enumerate(scene.legs):
            p = self._cubes[leg.cube].translation
            bottom = float(p[2]) - CUBE_SIZE / 2
            held = self._held == leg.cube
            target_xy, top = self._target(k)
            d = float(np.linalg.norm(p[:2] - target_xy))
            tests.append(held and bottom >= self._rest_bottom[leg.cube] + cfg.lift_height_m)
            tests.append(held and d <= cfg.transport_xy_tolerance_m and bottom >= top + cfg.transport_clearance_m)
            tests.append(not held and d <= cfg.place_xy_tolerance_m and abs(bottom - top) < 1e-6)
        rest = self._last_place_step is not None and self.steps - self._last_place_step >= cfg.rest_steps
        tests.append(rest and not self._regrasped)
        return tests

    def _latch_stages(self) -> int:
        """Latch the stages whose test holds and whose predecessor has latched; count the new ones."""
        new = 0
        for i, ok in enumerate(self._stage_tests()):
            if ok and not self._latched[i] and (i == 0 or self._latched[i - 1]):
                self._latched[i] = True
                new += 1
                if i == len(self.stages) - 2:
                    self._last_place_step = self.steps
                logger.debug("stage %s latched at step %d", self.stages[i], self.steps)
        return new

    def _render_frame(self) -> np.ndarray:
        scene = self._scene()
        plates = list(zip(scene.plate_xy, scene.plate_colors, strict=True))
        cubes = list(zip(self._cubes, scene.cube_colors, strict=True))
        return render_objects(self.model, self._data, self.camera, plates, cubes, self._q)

    def _observation(self) -> dict[str, np.ndarray]:
        return {CAMERA_KEY: self._frame.copy(), OBS_STATE: self._q.astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "stages": dict(zip(self.stages, self._latched, strict=True)),
            "is_success": self._latched[-1],
            "regrasped": self._regrasped,
            "held": self._held is not None,
            "cube_positions": [c.translation.copy() for c in self._cubes],
            "first_close_tcp_to_cube_m": self._first_close_m,  # None until the gripper is first told to close
            "scene_seed": self.scene_seed,
            "scene_index": self.scene_index,
        }


def make(task: str, **kwargs: Any) -> MultiStepEnv:
    """Entry point of the registered ids: ``gym.make("prowam/RoundTrip-v0", max_steps=...)``."""
    render_mode = kwargs.pop("render_mode", None)
    return MultiStepEnv(MultiStepConfig(task=task, **kwargs), render_mode=render_mode)
