"""Meta-World v3 tasks for prowam's evaluator, over LeRobot's own ``MetaworldEnv``.

The same env object ``lerobot-eval --env.type=metaworld`` steps (same renderer, camera, flip and
seeds), with three changes for the evaluator (``prowam eval RUN --env
prowam_env.metaworld:prowam/Metaworld-pick-place-v3``, ``prowam_env.rollout.rollout``):

- observations under the dataset's keys (``configs/metaworld/mapping.toml``):
  ``observation.images.top`` (the evaluator's ``pixels``) and ``observation.state`` (``agent_pos``);
- ``image_size`` (optional): frames resized as ``prowam ingest`` resizes them for a mapping's
  ``width`` / ``height``, for a policy trained on a smaller copy of the frames (``--env-kwargs
  '{"image_size": 128}'``); ``render()`` keeps the evaluator's full frame;
- a step cap, ``max_steps`` (default 3 x the longest of the task's 50 expert demonstrations recorded by
  ``scripts/record_metaworld.py`` from seed 0, ``EXPERT_STEPS_MAX``; 180 for a task not measured),
  since LeRobot's wrapper runs every failed episode to Meta-World's 500 steps whatever
  ``episode_length`` says, 500 renders of about 0.2 s each on a CPU;
- ``info["stages"]`` for the cumulative stage completion S_k, latched: ``grasp`` (both finger pads
  pressing on the object, Meta-World's ``touching_main_object``; its own ``grasp_success`` also
  asks for a 2 cm lift, which a demonstration to a low goal need not make), ``transport`` (the
  object within half its initial distance of the goal, Meta-World's ``obj_to_target``), ``place``
  (Meta-World's ``success``).

Registered ids: ``prowam/Metaworld-<task>`` for every task LeRobot describes (``TASK_DESCRIPTIONS``).
Importing this module needs ``metaworld`` (installed by the default set-up) and a GL
(``MUJOCO_GL=egl`` is set if unset).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from prowam_data.constants import OBS_IMAGES_PREFIX, OBS_STATE
from prowam_env.errors import EnvError

os.environ.setdefault("MUJOCO_GL", "egl")

IMAGE_KEY = f"{OBS_IMAGES_PREFIX}top"
ID_PREFIX = "prowam/Metaworld-"
DEFAULT_MAX_STEPS = 180
# the longest of 50 successful expert demonstrations (scripts/record_metaworld.py --seed 0, 2026-12-22)
EXPERT_STEPS_MAX = {"pick-place-v3": 62, "shelf-place-v3": 119, "push-v3": 75}


class MetaworldTask(gym.Env):
    """One Meta-World v3 task as prowam's evaluator reads it (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str = "pick-place-v3",
        max_steps: int | None = None,
        image_size: int | tuple[int, int] | list[int] | None = None,
    ) -> None:
        from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv

        if task not in TASK_DESCRIPTIONS:
            raise EnvError(
                f"unknown Meta-World task {task!r}; LeRobot knows {len(TASK_DESCRIPTIONS)} (e.g. pick-place-v3)"
            )
        if max_steps is None:
            max_steps = 3 * EXPERT_STEPS_MAX[task] if task in EXPERT_STEPS_MAX else DEFAULT_MAX_STEPS
        if max_steps < 1:
            raise EnvError(f"max_steps must be >= 1, got {max_steps}")
        # (H, W) the frames are resized to, as `prowam ingest` resizes with a mapping's width / height
        size = (image_size, image_size) if isinstance(image_size, int) else image_size
        if size is not None and (len(size) != 2 or min(size) < 1):
            raise EnvError(f"image_size must be a size in pixels or [height, width], got {image_size!r}")
        self.image_size = None if size is None else (int(size[0]), int(size[1]))
        self.inner = MetaworldEnv(task=task, obs_type="pixels_agent_pos")
        self.task = self.inner.task_description  # the instruction
        self.max_steps = max_steps
        self.render_mode = "rgb_array"
        pixels = self.inner.observation_space["pixels"]
        if self.image_size is not None:
            pixels = spaces.Box(0, 255, shape=(*self.image_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(
            {IMAGE_KEY: pixels, OBS_STATE: spaces.Box(-1000.0, 1000.0, shape=(4,), dtype=np.float64)}
        )
        self.action_space = self.inner.action_space
        self._steps = 0
        self._stages = {"grasp": False, "transport": False, "place": False}
        self._start_distance: float | None = None
        self._last_pixels: np.ndarray | None = None

    def _obs(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        self._last_pixels = raw["pixels"]
        image = raw["pixels"]
        if self.image_size is not None:
            from prowam_data.readers import resize_image

            image = resize_image(image, self.image_size[1], self.image_size[0])
        return {IMAGE_KEY: image, OBS_STATE: np.asarray(raw["agent_pos"], dtype=np.float64)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # noqa: ANN201
        super().reset(seed=seed)
        raw, info = self.inner.reset(seed=seed)
        self._steps = 0
        self._stages = dict.fromkeys(self._stages, False)
        self._start_distance = None
        return self._obs(raw), {**info, "task": self.task, "stages": dict(self._stages)}

    def step(self, action: np.ndarray):  # noqa: ANN201
        raw, reward, terminated, truncated, info = self.inner.step(np.asarray(action, dtype=np.float32))
        self._steps += 1
        distance = info.get("obj_to_target")
        if distance is not None:
            self._start_distance = float(distance) if self._start_distance is None else self._start_distance
            self._stages["transport"] |= float(distance) < 0.5 * self._start_distance
        self._stages["grasp"] |= bool(self.inner._env.touching_main_object)  # both finger pads on the object
        self._stages["place"] |= bool(info.get("is_success", False))
        truncated = bool(truncated) or self._steps >= self.max_steps
        info = {**info, "task": self.task, "stages": dict(self._stages)}
        return self._obs(raw), float(reward), bool(terminated), truncated, info

    def render(self) -> np.ndarray:
        """The last observation's frame (LeRobot's wrapper resets itself on success, so rendering
        afterwards would show the next scene)."""
        if self._last_pixels is None:
            raise EnvError("render() before reset()")
        return self._last_pixels

    def close(self) -> None:
        self.inner.close()


def camera_calibration(env: MetaworldTask) -> dict[str, Any]:
    """Pinhole calibration of the frames ``env`` returns (LeRobot's ``corner2`` camera, both image axes
    flipped as LeRobot flips them), in ``[model.camera]``'s form (``prowam_model.wam.anchors.CameraConfig``):
    OpenCV optical frame, world = MuJoCo's world, the frame of ``prowam.ee_pos`` for ``metaworld_sawyer``.

    MuJoCo's camera looks along its -z with y up, so the optical frame is ``R diag(1, -1, -1)``; a
    frame flipped on both axes is that frame turned half a turn about its z axis, ``R diag(-1, 1, -1)``,
    with the principal point at the centre either way."""
    import mujoco

    if env._last_pixels is None:
        raise EnvError("camera_calibration() before reset(): the camera is placed on the first reset")
    inner = env.inner._env
    cid = mujoco.mj_name2id(inner.model, mujoco.mjtObj.mjOBJ_CAMERA, env.inner.camera_name)
    height, width = env._last_pixels.shape[:2]
    f = 0.5 * height / np.tan(np.deg2rad(float(inner.model.cam_fovy[cid])) / 2.0)  # MuJoCo's fovy is vertical
    R = inner.data.cam_xmat[cid].reshape(3, 3) @ np.diag([-1.0, 1.0, -1.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, inner.data.cam_xpos[cid]
    return {
        "width": int(width), "height": int(height), "fx": float(f), "fy": float(f),
        "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0, "T_world_camera": T.tolist(),
    }  # fmt: skip


def register_all() -> list[str]:
    """Register ``prowam/Metaworld-<task>`` for every task LeRobot describes; the ids."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    ids = []
    for task in TASK_DESCRIPTIONS:
        env_id = f"{ID_PREFIX}{task}"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="prowam_env.metaworld:MetaworldTask", kwargs={"task": task})
        ids.append(env_id)
    return ids


register_all()
