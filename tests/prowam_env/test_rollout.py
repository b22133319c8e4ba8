"""rollout(): success rate, cumulative stage completion S_k, video, policy-output checks."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest

from prowam_env import (
    ENV_ID,
    EnvError,
    EpisodeOutcome,
    PickPlaceConfig,
    PickPlaceEnv,
    RolloutResult,
    ScriptedExpert,
    cumulative_stage_completion,
    rollout,
    wilson_interval,
)
from prowam_env.world import GRIPPER_OPEN_CMD


class OpenGripperExpert(ScriptedExpert):
    """The expert's arm motion with the gripper always commanded open."""

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        chunk = super().act(observation, instruction).copy()
        chunk[:, 7] = GRIPPER_OPEN_CMD
        return chunk


class FlatPolicy:
    """Returns a single action instead of a chunk."""

    def reset(self) -> None:
        pass

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        return np.zeros(8)


def test_expert_rollout_succeeds_and_writes_the_first_episode_video(tmp_path: Path) -> None:
    env = gym.make(ENV_ID)
    video = tmp_path / "videos" / "episode_0.mp4"
    result = rollout(env, ScriptedExpert(env), episodes=3, seed=10, video_path=video)
    assert [e.seed for e in result.episodes] == [10, 11, 12]
    assert [e.success for e in result.episodes] == [True, True, True]
    assert result.success_rate == 1.0
    assert result.stage_completion == [1.0, 1.0, 1.0]
    assert all(e.stages == (True, True, True) for e in result.episodes)
    assert all(e.task.startswith("pick up the ") for e in result.episodes)
    # Video: the reset frame plus one per step, 128 x 128
    cap = cv2.VideoCapture(str(video))
    frames = []
    while (frame := cap.read())[0]:
        frames.append(frame[1])
    cap.release()
    assert len(frames) == result.episodes[0].steps + 1
    assert frames[0].shape == (128, 128, 3)
    # JSON summary
    summary = json.loads(json.dumps(result.to_dict()))
    assert summary["stage_completion"] == {"S_1": 1.0, "S_2": 1.0, "S_3": 1.0}
    assert summary["video_path"] == str(video)
    assert [e["seed"] for e in summary["per_episode"]] == [10, 11, 12]
    assert summary["success_ci95"] == pytest.approx(list(wilson_interval(3, 3)))
    # the expert closes with the TCP on the cube centre (well inside the 15 mm grasp tolerance)
    assert all(e.first_close_error_mm is not None and e.first_close_error_mm < 5.0 for e in result.episodes)
    assert summary["first_close_error_mm_median"] < 5.0


def test_open_gripper_policy_never_grasps() -> None:
    env = PickPlaceEnv(PickPlaceConfig(max_steps=120))  # past the expert's whole schedule (<= 97 steps)
    result = rollout(env, OpenGripperExpert(env), episodes=2, seed=0)
    assert result.success_rate == 0.0
    assert result.stage_completion == [0.0, 0.0, 0.0]
    assert [e.steps for e in result.episodes] == [120, 120]  # truncated, not terminated


def test_cumulative_stage_completion_arithmetic() -> None:
    stages = [
        (True, True, True),
        (True, True, False),
        (True, False, False),
        (False, False, False),
        (True, False, True),  # stage 3 without stage 2 does not count for S_3
    ]
    assert cumulative_stage_completion(stages) == [4 / 5, 2 / 5, 1 / 5]
    outcomes = [EpisodeOutcome(i, "t", s[-1], s, 10 + i) for i, s in enumerate(stages)]
    result = RolloutResult(outcomes)
    assert result.success_rate == pytest.approx(2 / 5)
    assert result.stage_completion == pytest.approx([0.8, 0.4, 0.2])
    assert result.to_dict()["mean_steps"] == 12.0
    with pytest.raises(EnvError, match="at least one episode"):
        cumulative_stage_completion([])
    with pytest.raises(EnvError, match="same number of stages"):
        cumulative_stage_completion([(True,), (True, False)])


class HoldRecorder:
    """Holds still, and records the hold action each episode's reset was given."""

    def __init__(self) -> None:
        self.holds: list[np.ndarray] = []

    def reset(self, hold_action: np.ndarray) -> None:
        self.holds.append(hold_action)

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        return self.holds[-1][None]


def test_start_hold_passes_each_episodes_hold_action_and_needs_an_env_that_has_one() -> None:
    env = PickPlaceEnv(PickPlaceConfig(max_steps=5))
    policy = HoldRecorder()
    result = rollout(env, policy, episodes=2, seed=4, start_hold=True)
    assert result.success_rate == 0.0 and len(policy.holds) == 2
    for seed, hold in zip((4, 5), policy.holds, strict=True):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(hold, env.hold_action())
        np.testing.assert_array_equal(hold[:7], obs["observation.state"][:7])

    class NoHold(gym.Env):
        pass

    with pytest.raises(EnvError, match="start_hold: the env NoHold has no hold_action"):
        rollout(NoHold(), policy, episodes=1, seed=0, start_hold=True)


def test_rollout_rejects_bad_policy_output_and_episode_count() -> None:
    env = PickPlaceEnv()
    with pytest.raises(EnvError, match=r"action chunk of shape \(k, 8\), got \(8,\)"):
        rollout(env, FlatPolicy(), episodes=1, seed=0)
    with pytest.raises(EnvError, match="episodes must be >= 1"):
        rollout(env, FlatPolicy(), episodes=0, seed=0)


def test_wilson_interval_known_values_and_bad_counts() -> None:
    assert wilson_interval(10, 20) == pytest.approx((0.2993, 0.7007), abs=1e-4)
    lo, hi = wilson_interval(0, 20)  # 0 of 20 still allows 16%
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(50, 50) == pytest.approx((0.9287, 1.0), abs=1e-4)
    with pytest.raises(EnvError, match="0 <= successes <= n"):
        wilson_interval(3, 2)
    with pytest.raises(EnvError, match="n >= 1"):
        wilson_interval(0, 0)
