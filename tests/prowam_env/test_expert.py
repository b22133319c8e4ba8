"""ScriptedExpert: succeeds, latches the stages in order, retraces the logged demonstration."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np
import pytest

from prowam_data.constants import OBS_STATE
from prowam_env import STAGES, EnvError, PickPlaceEnv, ScriptedExpert


def test_stages_latch_in_order_and_the_expert_retraces_the_generator(gen: ModuleType, gen_episode0: Any) -> None:
    model, data, ep = gen_episode0
    env = PickPlaceEnv()
    obs, info = env.reset(seed=0, options={"index": 0})
    expert = ScriptedExpert(env)
    expert.reset()
    first_latched: dict[str, int] = {}
    total_reward = 0.0
    max_joint_err = 0.0
    step = 0
    done = False
    while not done:
        chunk = expert.act(obs, env.task)
        assert chunk.shape == (1, 8)
        obs, reward, terminated, truncated, info = env.step(chunk[0])
        step += 1
        total_reward += reward
        done = terminated or truncated
        for name in STAGES:
            if info["stages"][name]:
                first_latched.setdefault(name, step)
            else:
                assert name not in first_latched, f"{name} un-latched at step {step}"
        # The generator's logged joints at the same time (its camera-frame interpolation)
        q_gen, _ = gen.state_at(model, data, ep, step * 10**9 // 15)
        max_joint_err = max(max_joint_err, float(np.abs(obs[OBS_STATE] - q_gen).max()))
    assert terminated and not truncated and info["is_success"]
    assert total_reward == 3.0
    assert first_latched["grasp"] < first_latched["transport"] < first_latched["place"] == step
    assert max_joint_err < 1e-5
    # Released on the plate where the generator put it
    assert info["cube_position"] == pytest.approx(ep.cube_final, abs=1e-5)
    # Success at the first step whose start is at or after the generator's open command (100 Hz tick)
    assert step == -(-ep.open_tick * 15 // 100) + 1


def test_expert_needs_a_reset_env() -> None:
    env = PickPlaceEnv()
    expert = ScriptedExpert(env)
    with pytest.raises(EnvError, match="reset the env first"):
        expert.reset()
    with pytest.raises(EnvError, match="call reset"):
        expert.act({}, "")
    with pytest.raises(EnvError, match="needs a PickPlaceEnv"):
        ScriptedExpert(object())  # type: ignore[arg-type]
