"""Meta-World through prowam's evaluator: LeRobot's env object, the dataset's keys, a step cap, S_k."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("metaworld")

from prowam_data.constants import OBS_STATE  # noqa: E402
from prowam_env import rollout  # noqa: E402
from prowam_env.errors import EnvError  # noqa: E402
from prowam_env.metaworld import IMAGE_KEY, MetaworldTask  # noqa: E402


class Expert:
    """Meta-World's scripted expert on the underlying env's state, as a prowam policy."""

    def __init__(self, env: MetaworldTask) -> None:
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        assert instruction == self.env.task
        raw = self.env.inner._env._get_obs()
        return np.clip(self.env.inner.expert_policy.get_action(raw), -1.0, 1.0)[None]


class Still:
    def reset(self) -> None:
        pass

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        return np.zeros((1, 4))


def test_the_expert_completes_every_stage_and_frames_are_lerobots() -> None:
    env = gym.make("prowam/Metaworld-pick-place-v3").unwrapped
    obs, info = env.reset(seed=3)
    assert set(obs) == {IMAGE_KEY, OBS_STATE} and obs[OBS_STATE].shape == (4,)
    assert info["task"] == "Pick and place a puck to a goal"
    from lerobot.envs.metaworld import MetaworldEnv

    theirs = MetaworldEnv(task="pick-place-v3", obs_type="pixels_agent_pos")
    ref, _ = theirs.reset(seed=3)
    np.testing.assert_array_equal(obs[IMAGE_KEY], ref["pixels"])  # the evaluator's own frame
    np.testing.assert_array_equal(obs[OBS_STATE], ref["agent_pos"])
    theirs.close()
    result = rollout(env, Expert(env), episodes=2, seed=0)
    assert result.success_rate == 1.0 and result.stage_completion == [1.0, 1.0, 1.0]
    assert all(45 <= e.steps <= 60 for e in result.episodes)
    env.close()


def test_a_policy_that_never_moves_is_cut_at_max_steps_with_no_stage() -> None:
    env = MetaworldTask("pick-place-v3", max_steps=12)
    result = rollout(env, Still(), episodes=1, seed=0)
    (ep,) = result.episodes
    assert ep.steps == 12 and not ep.success and ep.stages == (False, False, False)
    env.close()
    with pytest.raises(EnvError, match="unknown Meta-World task 'pick-place-v9'"):
        MetaworldTask("pick-place-v9")
    with pytest.raises(EnvError, match="max_steps must be >= 1, got 0"):
        MetaworldTask("pick-place-v3", max_steps=0)
