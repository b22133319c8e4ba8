"""PickPlaceEnv: seeding, spaces, rendering equal to the generator's, grasp physics, API checks."""

from __future__ import annotations

import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from prowam_data.constants import OBS_STATE
from prowam_env import ENV_ID, EnvError, PickPlaceConfig, PickPlaceEnv
from prowam_env.world import (
    CAMERA_KEY,
    CUBE_SIZE,
    GRIPPER_OPEN_CMD,
    PLATE_HEIGHT,
    fk_tcp,
    render,
    solve_ik,
    topdown,
)

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data"
CAM_TOPIC = "/camera/color/image_raw/compressed"


@pytest.fixture(scope="module")
def env() -> PickPlaceEnv:
    return PickPlaceEnv(render_mode="rgb_array")


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(float) - b.astype(float)) ** 2))
    return float("inf") if mse == 0.0 else 10.0 * np.log10(255.0**2 / mse)


def test_reset_is_deterministic_per_seed_and_differs_across_seeds(env: PickPlaceEnv) -> None:
    obs_a, info_a = env.reset(seed=7)
    scene_a = env.scene
    obs_b, info_b = env.reset(seed=7)
    assert scene_a is not None and env.scene is not None
    assert scene_a.to_dict() == env.scene.to_dict()
    assert np.array_equal(obs_a[CAMERA_KEY], obs_b[CAMERA_KEY])
    assert np.array_equal(obs_a[OBS_STATE], obs_b[OBS_STATE])
    assert info_a["task"] == info_b["task"] == env.task
    obs_c, _ = env.reset(seed=8)
    assert not np.array_equal(obs_a[OBS_STATE], obs_c[OBS_STATE])
    assert not np.array_equal(obs_a[CAMERA_KEY], obs_c[CAMERA_KEY])
    assert not np.allclose(scene_a.cube_xy, env.scene.cube_xy)
    # Unseeded resets continue the seeded generator: the same sequence after the same seed
    env.reset(seed=3)
    follow_1 = [env.reset()[1]["scene_seed"] for _ in range(3)]
    env.reset(seed=3)
    follow_2 = [env.reset()[1]["scene_seed"] for _ in range(3)]
    assert follow_1 == follow_2 and len(set(follow_1)) == 3


def test_observations_match_the_observation_space(env: PickPlaceEnv) -> None:
    obs, info = env.reset(seed=0)
    assert set(obs) == {CAMERA_KEY, OBS_STATE} == set(env.observation_space.spaces)
    assert obs[CAMERA_KEY].shape == (128, 128, 3) and obs[CAMERA_KEY].dtype == np.uint8
    assert obs[OBS_STATE].shape == (9,) and obs[OBS_STATE].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (8,)
    assert info["stages"] == {"grasp": False, "transport": False, "place": False}
    assert info["is_success"] is False
    # The fingers start open (width 0.08 m = 2 x 0.04)
    assert obs[OBS_STATE][7:] == pytest.approx([0.04, 0.04])
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert (reward, terminated, truncated) == (0.0, False, False)
    assert np.array_equal(env.render(), obs[CAMERA_KEY])


def test_reset_renders_the_generators_first_frame(env: PickPlaceEnv, gen: ModuleType, gen_episode0: Any) -> None:
    model, data, ep = gen_episode0
    obs, info = env.reset(seed=0, options={"index": 0})
    assert info["task"] == ep.instruction
    # Through the generator's own code path (its joints and cube at t = 0, its render call)
    q, oMcube = gen.state_at(model, data, ep, 0)
    expected = render(model, data, gen.make_camera(), ep.scene, q, oMcube)
    frame = obs[CAMERA_KEY]
    assert np.abs(frame.astype(int) - expected.astype(int)).max() <= 1
    assert np.mean(frame != expected) < 1e-3
    # ... and the committed MCAP's first camera frame, up to its JPEG error
    with (SAMPLE / "mcap" / "episode_000.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msg = next(m for _, ch, _, m in reader.iter_decoded_messages(topics=[CAM_TOPIC]))
    logged = cv2.cvtColor(cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert _psnr(frame, logged) > 30.0
    # A different scene renders differently from the logged frame
    other = env.reset(seed=0, options={"index": 1})[0][CAMERA_KEY]
    assert _psnr(other, logged) < _psnr(frame, logged) - 5.0


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(7), r"shape \(8,\).*got shape \(7,\)"),
        (np.zeros((1, 8)), r"shape \(8,\).*got shape \(1, 8\)"),
        (np.zeros(9), r"got shape \(9,\)"),
        (np.full(8, np.nan), "finite"),
        ("open", "numeric array"),
    ],
)
def test_malformed_action_raises(env: PickPlaceEnv, action: Any, match: str) -> None:
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    with pytest.raises(EnvError, match=match):
        env.step(action)


def test_step_before_reset_and_bad_options_raise() -> None:
    fresh = PickPlaceEnv()
    with pytest.raises(EnvError, match="reset"):
        fresh.step(np.zeros(8))
    with pytest.raises(EnvError, match="unknown reset options"):
        fresh.reset(seed=0, options={"scene": 1})
    with pytest.raises(EnvError, match="'index' must be an int"):
        fresh.reset(seed=0, options={"index": -1})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"max_steps": 0}, "max_steps must be >= 1"),
        ({"tracking_gain": 1.5}, "tracking_gain"),
        ({"grasp_tolerance_m": 0.0}, "grasp_tolerance_m must be > 0"),
        ({"place_xy_tolerance_m": 0.2}, "exceeds the plate radius"),
    ],
)
def test_config_validation(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(EnvError, match=match):
        PickPlaceConfig(**kwargs)


def test_arm_tracks_the_command_at_the_velocity_limit(env: PickPlaceEnv) -> None:
    obs, _ = env.reset(seed=0)
    q0 = obs[OBS_STATE].astype(float)
    target = q0[:7].copy()
    target[0] += 0.05  # reachable within one step (limit 2.175 rad/s x 1/15 s = 0.145 rad)
    target[1] += 0.5  # not: rate-limited
    obs, *_ = env.step(np.append(target, GRIPPER_OPEN_CMD))
    q1 = obs[OBS_STATE].astype(float)
    assert q1[0] == pytest.approx(target[0], abs=1e-6)
    assert q1[1] - q0[1] == pytest.approx(env.model.velocityLimit[1] / 15.0, rel=1e-5)
    assert np.allclose(q1[2:7], q0[2:7], atol=1e-6)


def test_hold_action_keeps_the_robot_where_it_is(env: PickPlaceEnv) -> None:
    obs, _ = env.reset(seed=3)
    q0 = obs[OBS_STATE].copy()
    hold = env.hold_action()
    assert hold.shape == env.action_space.shape and hold[7] == pytest.approx(q0[7] + q0[8])
    for _ in range(5):
        obs, *_ = env.step(env.hold_action())
    np.testing.assert_allclose(obs[OBS_STATE], q0, atol=1e-6)
    env.step(np.append(q0[:7] + 0.05, 0.0))  # moving and closing: the hold is the state reached since
    q1 = env.step(env.hold_action())[0][OBS_STATE].copy()
    np.testing.assert_allclose(env.step(env.hold_action())[0][OBS_STATE], q1, atol=1e-6)
    with pytest.raises(EnvError, match="call reset"):
        PickPlaceEnv().hold_action()


def _reach_then_close(env: PickPlaceEnv, offset: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Drive the TCP (top-down, gripper open) to the cube centre + offset, then command it closed."""
    assert env.scene is not None
    data = env.model.createData()
    oMdes = topdown(np.array([*env.scene.cube_xy, CUBE_SIZE / 2]) + offset, env.scene.cube_yaw)
    q = np.concatenate([env.scene.q_start, [0.04, 0.04]])
    for _ in range(5):
        q = solve_ik(env.model, data, oMdes, q, env.scene.q_start)
    for _ in range(20):
        obs, _, _, _, info = env.step(np.append(q[:7], GRIPPER_OPEN_CMD))
    assert not info["held"]
    tcp = fk_tcp(env.model, data, obs[OBS_STATE].astype(float)).translation
    assert np.linalg.norm(tcp - oMdes.translation) < 1e-4
    for _ in range(13):  # 0.87 s: 0.8 s closes the fingers fully at 0.1 m/s
        obs, _, _, _, info = env.step(np.append(q[:7], 0.0))
    return obs, info


def test_closing_at_the_cube_grasps_it_and_elsewhere_does_not(env: PickPlaceEnv) -> None:
    env.reset(seed=0)
    obs, info = _reach_then_close(env, np.zeros(3))
    assert info["held"]
    assert 2 * obs[OBS_STATE][7] == pytest.approx(CUBE_SIZE)  # the cube stops the fingers
    assert info["stages"]["grasp"] is False  # held but not lifted yet
    env.reset(seed=0)
    obs, info = _reach_then_close(env, np.array([0.0, 0.0, 0.04]))  # 4 cm above the cube centre
    assert not info["held"]
    assert 2 * obs[OBS_STATE][7] == pytest.approx(0.0, abs=1e-7)  # closed on nothing
    assert env.scene is not None
    assert info["cube_position"] == pytest.approx([*env.scene.cube_xy, CUBE_SIZE / 2])
    assert info["first_close_tcp_to_cube_m"] == pytest.approx(0.04, abs=1e-4)  # where the first close was commanded


def test_first_close_distance_is_none_until_a_close_is_commanded(env: PickPlaceEnv) -> None:
    obs, info = env.reset(seed=0)
    assert info["first_close_tcp_to_cube_m"] is None
    q = obs[OBS_STATE].astype(float)
    _, _, _, _, info = env.step(np.append(q[:7], 0.08))  # open: no close yet
    assert info["first_close_tcp_to_cube_m"] is None
    _, _, _, _, info = env.step(np.append(q[:7], 0.0))
    first = info["first_close_tcp_to_cube_m"]
    assert first is not None and first > 0.1  # the start pose is far above the cube
    _, _, _, _, info = env.step(np.append(q[:7], 0.0))
    assert info["first_close_tcp_to_cube_m"] == first  # only the first close counts


def test_stages_latch_only_in_order(env: PickPlaceEnv) -> None:
    env.reset(seed=0)
    obs, info = _reach_then_close(env, np.zeros(3))
    assert info["held"] and env.scene is not None
    # Slide the held cube low (never lifted) onto the plate along a straight line, then open
    data = env.model.createData()
    q = obs[OBS_STATE].astype(float)
    start = np.array([*env.scene.cube_xy, CUBE_SIZE / 2])
    goal = np.array([*env.scene.plate_xy, PLATE_HEIGHT + CUBE_SIZE / 2])
    for s in np.linspace(0.0, 1.0, 30):
        q = solve_ik(env.model, data, topdown(start + s * (goal - start), env.scene.cube_yaw), q, env.scene.q_start)
        obs, reward, terminated, _, info = env.step(np.append(q[:7], 0.0))
        assert info["held"] and reward == 0.0
    obs, reward, terminated, truncated, info = env.step(np.append(q[:7], GRIPPER_OPEN_CMD))
    assert not info["held"]
    # The cube rests on the plate, but grasp (lift) and transport (clearance) never latched: no place
    assert info["cube_position"] == pytest.approx(goal, abs=1e-4)
    assert info["stages"] == {"grasp": False, "transport": False, "place": False}
    assert (reward, terminated, truncated, info["is_success"]) == (0.0, False, False, False)


def test_check_env_passes() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array")
    assert isinstance(env.unwrapped, PickPlaceEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The only remark: the action space is the dataset's (joint targets), not normalised to [-1, 1]
    messages = [str(w.message) for w in caught]
    assert all("symmetric and normalized space" in m for m in messages), messages
    env.close()
