"""MultiStepEnv (prowam/RoundTrip-v0, prowam/Stack-v0): the expert retraces the generator and latches
every stage in order, a grasp after the last place fails, the rollout reports the env's S_k, bad
configs and options are refused."""

from __future__ import annotations

from types import ModuleType

import gymnasium as gym
import numpy as np
import pytest

import prowam_env
from prowam_data.constants import OBS_STATE
from prowam_env import EnvError, MultiStepConfig, MultiStepEnv, ScriptedExpert, rollout
from prowam_env.multi_step import stage_names
from prowam_env.world import CAMERA_KEY, CUBE_SIZE, GRIPPER_CLOSE_CMD, GRIPPER_OPEN_CMD, GRIPPER_SPEED, solve_ik

FAST = 0.5  # the expert's (and the generator's) motions at half their durations: short episodes


class ExpertPolicy:
    def __init__(self, env: MultiStepEnv) -> None:
        self.expert = ScriptedExpert(env, duration_scale=FAST)

    def reset(self) -> None:
        self.expert.reset()

    def act(self, observation: dict, instruction: str) -> np.ndarray:
        return self.expert.act(observation, instruction)


def test_expert_retraces_the_generator_and_latches_every_stage_in_order(gen: ModuleType) -> None:
    """At full durations (faster ones exceed the joint speed limits the env enforces); the stack's
    legs are the same code, and it succeeds through the rollout test below."""
    task = "roundtrip"
    model, data = gen.load_panda()
    ep = gen.plan_task_episode(model, data, task, 1, 0)
    gen.simulate_task(model, data, ep)
    env = gym.make(prowam_env.ENV_IDS[task]).unwrapped
    obs, info = env.reset(seed=0, options={"index": 1})
    assert env.task == ep.instruction
    cam = gen.make_camera()
    assert np.array_equal(obs[CAMERA_KEY], ep.frame(model, data, cam, 0))  # the generator's first frame
    expert = ScriptedExpert(env)
    expert.reset()
    first: dict[str, int] = {}
    total, step, done, max_err, max_finger_err = 0.0, 0, False, 0.0, 0.0
    while not done:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs, env.task)[0])
        step += 1
        total += reward
        done = terminated or truncated
        for name, latched in info["stages"].items():
            if latched:
                first.setdefault(name, step)
            else:
                assert name not in first, f"{name} un-latched at step {step}"
        x = step * 100 / 15  # the generator's joints at the same time (its camera-frame interpolation)
        k0 = min(int(x), ep.n_ticks)
        q_gen = (1 - (x - k0)) * ep.q[k0] + (x - k0) * ep.q[min(k0 + 1, ep.n_ticks)]
        err = np.abs(obs[OBS_STATE] - q_gen)
        max_err, max_finger_err = max(max_err, float(err[:7].max())), max(max_finger_err, float(err[7:].max()))
    assert terminated and not truncated and info["is_success"] and not info["regrasped"]
    assert list(info["stages"]) == list(stage_names(2)) and total == 7.0
    order = [first[name] for name in stage_names(2)]
    assert order == sorted(order) and first["rest"] - first["place_2"] == env.config.rest_steps
    assert max_err < 1e-5
    # The fingers lag by less than one control step: the expert's gripper command switches on the 15 Hz
    # grid, the generator's at its 100 Hz tick (an open tick between two steps)
    assert max_finger_err <= GRIPPER_SPEED / 2 / 15 + 1e-9
    # Every cube where the generator left it
    finals = [track[-1][1].translation for track in ep.cube_rest]
    for got, want in zip(info["cube_positions"], finals, strict=True):
        assert got == pytest.approx(want, abs=1e-5)


def test_a_grasp_after_the_last_place_ends_the_episode_as_a_failure() -> None:
    """On the round trip the last pose is the first pre-grasp pose: a policy that grasps there again
    (what the frame alone suggests) fails."""
    env = MultiStepEnv(MultiStepConfig(task="roundtrip", rest_steps=100))  # time to come back for it
    obs, _ = env.reset(seed=2)
    expert = ScriptedExpert(env, duration_scale=FAST)
    expert.reset()
    info: dict = {}
    while not info.get("stages", {}).get("place_2"):
        obs, _, terminated, _, info = env.step(expert.act(obs, env.task)[0])
        assert not terminated
    # Replay the first grasp's descent and close from the first leg's plan, from here
    plan = env.demonstration(env.model.createData(), FAST)
    wp = {w.name: w for w in plan.waypoints}
    q = obs[OBS_STATE].astype(np.float64)
    q_grasp = solve_ik(env.model, env.model.createData(), wp["grasp_1"].oMtcp, q, env.scene.q_start)
    for _ in range(20):  # descend (open)
        obs, _, terminated, _, info = env.step(np.append(q_grasp[:7], GRIPPER_OPEN_CMD))
        assert not terminated
    for _ in range(15):  # close
        obs, _, terminated, truncated, info = env.step(np.append(q_grasp[:7], GRIPPER_CLOSE_CMD))
        if terminated:
            break
    assert terminated and info["regrasped"] and not info["is_success"] and not info["stages"]["rest"]


def test_rollout_reports_the_envs_own_stages_and_the_stack_is_built() -> None:
    env = MultiStepEnv(MultiStepConfig(task="stack"))
    result = rollout(env, ExpertPolicy(env), episodes=1, seed=5)
    first, second = env.scene.legs[0].cube, env.scene.legs[1].cube
    lower, upper = env._cubes[first].translation, env._cubes[second].translation
    assert np.allclose(upper[:2], lower[:2], atol=1e-3) and upper[2] == pytest.approx(lower[2] + CUBE_SIZE)
    d = result.to_dict()
    assert d["stage_names"] == list(stage_names(2)) and d["success_rate"] == 1.0
    assert list(d["stage_completion"]) == [f"S_{k}" for k in range(1, 8)]
    assert d["per_episode"][0]["stages"] == [True] * 7


def test_hold_action_keeps_the_robot_where_it_is() -> None:
    env = MultiStepEnv(MultiStepConfig(task="roundtrip"))
    obs, _ = env.reset(seed=2)
    for _ in range(4):
        step = env.step(env.hold_action())[0]
    np.testing.assert_allclose(step["observation.state"], obs["observation.state"], atol=1e-6)


def test_registered_ids_take_config_fields() -> None:
    env = gym.make("prowam/Stack-v0", max_steps=3).unwrapped
    assert isinstance(env, MultiStepEnv) and env.config.task == "stack" and env.config.max_steps == 3
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, _, terminated, truncated, _ = env.step(np.append(obs[OBS_STATE][:7], GRIPPER_OPEN_CMD))
    assert truncated and not terminated


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"task": "spin"}, "task must be one of"),
        ({"max_steps": 0}, "max_steps must be >= 1, got 0"),
        ({"rest_steps": 0}, "rest_steps must be >= 1, got 0"),
        ({"tracking_gain": 1.5}, r"tracking_gain must be in \(0, 1\], got 1.5"),
        ({"grasp_tolerance_m": 0.0}, "grasp_tolerance_m must be > 0, got 0.0"),
        ({"place_xy_tolerance_m": 0.1}, "exceeds the plate radius 0.07"),
    ],
)
def test_bad_configs_are_refused(fields: dict, match: str) -> None:
    with pytest.raises(EnvError, match=match):
        MultiStepConfig(**fields)


def test_bad_use_is_refused() -> None:
    env = MultiStepEnv()
    with pytest.raises(EnvError, match="call reset"):
        env.step(np.zeros(8))
    env.reset(seed=0)
    with pytest.raises(EnvError, match="unknown reset options"):
        env.reset(seed=0, options={"colour": "red"})
    with pytest.raises(EnvError, match="'index' must be an int >= 0"):
        env.reset(seed=0, options={"index": -1})
    with pytest.raises(EnvError, match=r"shape \(8,\)"):
        env.step(np.zeros(7))
    with pytest.raises(EnvError, match="finite"):
        env.step(np.full(8, np.nan))
    with pytest.raises(EnvError, match="not both"):
        MultiStepEnv(MultiStepConfig(), max_steps=3)
