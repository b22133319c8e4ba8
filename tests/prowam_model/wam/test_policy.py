"""The online policy: SS-DTPE every tick, a new chunk every ``n_action_steps``, clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from prowam_model.wam.policy import PolicyError, ProWAMPolicy


def test_policy_updates_progress_every_tick_and_replans_every_n_action_steps(stage2: Path) -> None:
    policy = ProWAMPolicy.from_run(stage2, n_action_steps=3)
    calls = []
    sample = policy.model.wam.sample
    policy.model.wam.sample = lambda *a, **k: calls.append(1) or sample(*a, **k)  # type: ignore[method-assign]
    obs = {"observation.images.front": np.zeros((128, 128, 3), np.uint8), "observation.state": np.zeros(9, np.float32)}
    chunks, states = [], []
    for _ in range(7):
        chunks.append(policy.act(obs, "pick up the red cube and place it on the blue plate"))
        states.append(policy._state.z.clone())
    assert len(calls) == 3  # ticks 0, 3, 6
    assert [len(c) for c in chunks] == [3, 2, 1, 3, 2, 1, 3]
    assert np.allclose(chunks[1], chunks[0][1:])  # the same chunk, one action executed
    assert not torch.equal(states[0], states[1])  # SS-DTPE advanced on a tick without replanning
    policy.reset()
    again = policy.act(obs, "pick up the red cube and place it on the blue plate")
    assert np.allclose(again, chunks[0])  # reset: same memory, same noise


def test_policy_rejects_bad_observations(stage2: Path) -> None:
    policy = ProWAMPolicy.from_run(stage2)
    with pytest.raises(PolicyError, match="observation has no 'observation.images.front'"):
        policy.act({"observation.state": np.zeros(9)}, "x")
    with pytest.raises(PolicyError, match="has 7 values, the run expects 9"):
        policy.act({"observation.images.front": np.zeros((64, 64, 3), np.uint8), "observation.state": np.zeros(7)}, "x")
