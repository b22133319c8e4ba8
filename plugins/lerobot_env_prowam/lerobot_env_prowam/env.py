"""``prowam/PickPlace-v0``, ``prowam/RoundTrip-v0`` and ``prowam/Stack-v0`` with LeRobot's observation
keys, for LeRobot's evaluator.

Observations: ``pixels`` = {"front": uint8 (128, 128, 3)} and ``agent_pos`` = float32 (9,) (7 arm and
2 finger joints); LeRobot's ``preprocess_observation`` turns them into ``observation.images.front``
and ``observation.state``. The action is the dataset's: 7 arm joint targets (rad) and the gripper
width command (m). ``info`` carries ``is_success`` and the latched ``stages``; ``task`` and
``task_description`` are the episode's instruction. ``reset(seed=s)`` draws the scene that
``prowam eval --env prowam/PickPlace-v0`` draws for the same seed, so both evaluators roll out on the
same scenes; the multi-step tasks likewise (:class:`LeRobotMultiStep`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from prowam_data.constants import OBS_STATE
from prowam_env.multi_step import MultiStepConfig, MultiStepEnv
from prowam_env.pick_place import PickPlaceConfig, PickPlaceEnv
from prowam_env.world import CAMERA_KEY, FPS

GYM_ID = "lerobot_env_prowam/PickPlace-v0"
TASK_GYM_IDS = {"roundtrip": "lerobot_env_prowam/RoundTrip-v0", "stack": "lerobot_env_prowam/Stack-v0"}
CAMERA = CAMERA_KEY.rsplit(".", 1)[-1]  # "front": observation.images.front in the dataset
NEW_ROLLOUT_OPTION = "lerobot_new_rollout"  # lerobot.envs.utils.NEW_ROLLOUT_OPTION, passed by lerobot-eval


class LeRobotPickPlace(gym.Env[dict[str, Any], np.ndarray]):
    """The sample task with ``pixels``/``agent_pos`` observations (LeRobot's gym-env convention)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, max_steps: int = 200, scene_index: int = 0, render_mode: str | None = "rgb_array") -> None:
        self._wrap(PickPlaceEnv(PickPlaceConfig(max_steps=max_steps, scene_index=scene_index), render_mode=render_mode),
                   max_steps, render_mode)  # fmt: skip

    def _wrap(self, env: PickPlaceEnv | MultiStepEnv, max_steps: int, render_mode: str | None) -> None:
        self._env = env
        self.render_mode = render_mode
        self._max_episode_steps = max_steps  # read by lerobot-eval
        self.action_space = self._env.action_space
        inner = self._env.observation_space
        self.observation_space = spaces.Dict(
            {"pixels": spaces.Dict({CAMERA: inner[CAMERA_KEY]}), "agent_pos": inner[OBS_STATE]}
        )

    @property
    def task(self) -> str:
        return self._env.task

    @property
    def task_description(self) -> str:
        return self._env.task

    @property
    def unwrapped_env(self) -> PickPlaceEnv | MultiStepEnv:
        """The prowam env underneath (scene, stage tests)."""
        return self._env

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        return {"pixels": {CAMERA: obs[CAMERA_KEY]}, "agent_pos": obs[OBS_STATE]}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict]:
        super().reset(seed=seed)
        options = {k: v for k, v in (options or {}).items() if k != NEW_ROLLOUT_OPTION}
        obs, info = self._env.reset(seed=seed, options=options or None)
        return self._obs(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self._env.step(action)
        return self._obs(obs), reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        return self._env.render()


class LeRobotMultiStep(LeRobotPickPlace):
    """A multi-step task (``task``: roundtrip | stack) with LeRobot's observation keys."""

    def __init__(
        self,
        task: str = "roundtrip",
        max_steps: int = 500,
        scene_index: int = 0,
        rest_steps: int = 15,
        render_mode: str | None = "rgb_array",
    ) -> None:
        config = MultiStepConfig(task=task, max_steps=max_steps, scene_index=scene_index, rest_steps=rest_steps)
        self._wrap(MultiStepEnv(config, render_mode=render_mode), max_steps, render_mode)
