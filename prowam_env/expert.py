"""A scripted expert for the sample world's tasks: the generator's demonstration, replanned live.

It reads the env's true scene and demonstration timing and rebuilds the generator's TCP waypoint
schedule and gripper intervals (the env's ``demonstration``: :func:`prowam_env.world.plan_waypoints`
for ``prowam/PickPlace-v0``, :func:`prowam_env.tasks.plan_task` for the multi-step tasks), solves
the generator's warm-started CLIK chain at its 100 Hz ticks, and at each 15 Hz call commands the
joints the generator's robot has one control step ahead (the same linear interpolation between
ticks as its camera frames) plus the generator's gripper command (closed over each leg's
``grasp`` to ``place`` waypoints). On the default env the robot therefore retraces the logged
demonstration of the same scene.

Its interface is the policy interface of :func:`prowam_env.rollout.rollout`: ``reset()``, then
``act(observation, instruction)`` returning an action chunk of shape (k, 8) whose row 0 is
executed now (here k = 1).
"""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np

from prowam_env.errors import EnvError
from prowam_env.multi_step import MultiStepEnv
from prowam_env.pick_place import ACTION_DIM, PickPlaceEnv
from prowam_env.world import DT, FPS, GRIPPER_CLOSE_CMD, GRIPPER_OPEN_CMD, Plan, solve_ik, tcp_path

TICKS_PER_STEP = 1.0 / (FPS * DT)  # 100 Hz planner ticks per 15 Hz control step


class ScriptedExpert:
    """Open-loop replay of the generator's plan for ``env``'s current scene (call after ``env.reset``)."""

    def __init__(self, env: gym.Env, duration_scale: float = 1.0) -> None:
        unwrapped = getattr(env, "unwrapped", env)
        if not isinstance(unwrapped, PickPlaceEnv | MultiStepEnv):
            raise EnvError(f"ScriptedExpert needs a PickPlaceEnv or a MultiStepEnv, got {type(unwrapped).__name__}")
        if not duration_scale > 0.0:
            raise EnvError(f"duration_scale must be > 0, got {duration_scale}")
        self.env = unwrapped
        self.duration_scale = duration_scale
        self._data = unwrapped.model.createData()  # the expert's own data, the env's model
        self._plan: Plan | None = None
        self._q_ticks: list[np.ndarray] = []  # (9,) CLIK solution per 100 Hz tick, as generate.simulate()
        self._q_ref = np.zeros(7)
        self._k = 0

    def reset(self) -> None:
        """Replan from the env's current scene."""
        scene, timing = self.env.scene, self.env.timing
        if scene is None or timing is None:
            raise EnvError("ScriptedExpert.reset: reset the env first")
        self._plan = self.env.demonstration(self._data, self.duration_scale)
        self._q_ticks = []
        self._q_ref = scene.q_start.copy()
        self._k = 0

    def _q_at_tick(self, tick: int) -> np.ndarray:
        """The generator's joints at a 100 Hz tick (held after the last waypoint)."""
        assert self._plan is not None
        tick = min(tick, self._plan.end_tick)
        while len(self._q_ticks) <= tick:
            k = len(self._q_ticks)
            q_prev = self._q_ticks[-1] if self._q_ticks else np.concatenate([self._q_ref, [0.0, 0.0]])
            oMdes = tcp_path(self._plan.waypoints, k)
            self._q_ticks.append(solve_ik(self.env.model, self._data, oMdes, q_prev, self._q_ref))
        return self._q_ticks[tick]

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        """Action chunk (1, 8): the joints of the TCP path one step ahead, and the gripper command.

        The observation and instruction are not used: the expert knows the true scene."""
        if self._plan is None:
            raise EnvError("ScriptedExpert.act: call reset() first")
        tick_now = self._k * TICKS_PER_STEP
        tick_next = (self._k + 1) * TICKS_PER_STEP
        k0 = int(np.floor(tick_next))
        a = tick_next - k0
        q_next = (1.0 - a) * self._q_at_tick(k0)[:7] + a * self._q_at_tick(k0 + 1)[:7]
        closing = self._plan.closed_at(tick_now)
        width = GRIPPER_CLOSE_CMD if closing else GRIPPER_OPEN_CMD
        self._k += 1
        action = np.append(q_next, width).astype(np.float32)
        return action.reshape(1, ACTION_DIM)  # (k=1, 8)
