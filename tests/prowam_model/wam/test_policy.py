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


@pytest.mark.parametrize("async_lead", [0, 1, 2])
def test_every_tick_executes_the_action_planned_for_it(stage2: Path, async_lead: int) -> None:
    """A stand-in sampler writes (tick it was called at, chunk index) into each action: the action executed
    at tick t is always index t - t_plan of its chunk, synchronous or not, and asynchronous sampling starts
    ``async_lead`` ticks before the chunk in use runs out."""
    policy = ProWAMPolicy.from_run(stage2, n_action_steps=2, async_lead=async_lead)  # TINY_W: H_a = 4
    h_a, a_dim = policy.cfg.action_horizon, policy.model.progress.encoder.action_dim
    calls: list[int] = []

    def fake_sample(batch, generator=None, **kwargs):  # noqa: ANN001, ANN202
        tick = int(round(float(batch.t_norm[0]) * policy.cfg.mean_episode_length))
        calls.append(tick)
        actions = torch.zeros(1, h_a, a_dim)
        actions[0, :, 0] = tick  # normalised units: decoded below with the policy's own normaliser
        actions[0, :, 1] = torch.arange(h_a, dtype=torch.float32)
        return actions, None, torch.zeros(1)

    policy.model.wam.sample = fake_sample  # type: ignore[method-assign]
    obs = {"observation.images.front": np.zeros((64, 64, 3), np.uint8), "observation.state": np.zeros(9, np.float32)}
    for t in range(13):
        executed = policy.action_norm(policy.act(obs, "pick up the red cube and place it on the blue plate")[0])
        planned_at, index = round(float(executed[0])), round(float(executed[1]))
        assert planned_at + index == t, (t, planned_at, index)
    policy.close()
    expected = [0, 2, 4, 6] if async_lead == 0 else [0] + [2 * k - async_lead for k in (1, 2, 3)]
    assert calls[: len(expected)] == expected


@pytest.mark.parametrize("async_lead", [1, 2])
def test_hold_start_samples_the_first_chunk_in_the_background_while_the_robot_holds(
    stage2: Path, async_lead: int
) -> None:
    """With ``reset(hold_action=...)`` no tick samples a chunk itself: the first chunk is sampled in the
    background from tick 0's observation while ticks 0 .. L-1 execute the hold action, and it is then
    executed from its first action; later chunks start L ticks early as before."""
    import threading

    policy = ProWAMPolicy.from_run(stage2, n_action_steps=2, async_lead=async_lead)  # TINY_W: H_a = 4
    h_a, a_dim = policy.cfg.action_horizon, policy.model.progress.encoder.action_dim
    calls: list[tuple[int, str]] = []

    def fake_sample(batch, generator=None, **kwargs):  # noqa: ANN001, ANN202
        tick = int(round(float(batch.t_norm[0]) * policy.cfg.mean_episode_length))
        calls.append((tick, threading.current_thread().name))
        actions = torch.zeros(1, h_a, a_dim)
        actions[0, :, 0] = tick
        actions[0, :, 1] = torch.arange(h_a, dtype=torch.float32)
        return actions, None, torch.zeros(1)

    policy.model.wam.sample = fake_sample  # type: ignore[method-assign]
    obs = {"observation.images.front": np.zeros((64, 64, 3), np.uint8), "observation.state": np.zeros(9, np.float32)}
    hold = np.arange(8, dtype=np.float32) / 10
    instruction = "pick up the red cube and place it on the blue plate"
    for _episode in range(2):
        policy.reset(hold_action=hold)
        for t in range(11):
            chunk = policy.act(obs, instruction)
            if t < async_lead:
                np.testing.assert_array_equal(chunk[0], hold)
                continue
            planned_at, index = (round(float(v)) for v in policy.action_norm(chunk[0])[:2])
            assert planned_at + index + async_lead * (planned_at == 0) == t, (t, planned_at, index)
    policy.close()
    assert all(name.startswith("prowam-policy") for _, name in calls)  # none on the caller's thread
    assert [tick for tick, _ in calls[:4]] == [0] + [async_lead + 2 * k - async_lead for k in (1, 2, 3)]
    sync = ProWAMPolicy.from_run(stage2, n_action_steps=2)
    with pytest.raises(ValueError, match="hold_action needs the asynchronous mode"):
        sync.reset(hold_action=hold)
    with pytest.raises(ValueError, match="hold_action must be 8 finite values"):
        policy.reset(hold_action=np.zeros(7))
    with pytest.raises(ValueError, match="hold_action must be 8 finite values"):
        policy.reset(hold_action=np.full(8, np.nan))


def test_async_lead_must_fit_the_chunk(stage2: Path) -> None:
    with pytest.raises(ValueError, match="async_lead 5 must be in"):
        ProWAMPolicy.from_run(stage2, n_action_steps=4, async_lead=5)
    with pytest.raises(ValueError, match="async_lead \\+ n_action_steps <= H_a"):
        ProWAMPolicy.from_run(stage2, n_action_steps=4, async_lead=4)  # TINY_W: H_a = 4


def test_async_sampling_splits_the_cores_and_restores_the_callers_threads(stage2: Path) -> None:
    """The background sampler runs torch on ``sampler_threads``; the ticks while it samples on one thread;
    the caller's own thread count is back after every tick."""
    policy = ProWAMPolicy.from_run(stage2, n_action_steps=2, async_lead=1, sampler_threads=3)
    sample = policy.model.wam.sample
    seen: list[tuple[str, int]] = []

    def spy_sample(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        seen.append(("sampler", torch.get_num_threads()))
        return sample(*args, **kwargs)

    step = policy.model.progress.encoder.step

    def spy_step(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        seen.append(("tick" if policy._pending is not None else "tick alone", torch.get_num_threads()))
        return step(*args, **kwargs)

    policy.model.wam.sample = spy_sample  # type: ignore[method-assign]
    policy.model.progress.encoder.step = spy_step  # type: ignore[method-assign]
    obs = {"observation.images.front": np.zeros((64, 64, 3), np.uint8), "observation.state": np.zeros(9, np.float32)}
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        for _ in range(5):
            policy.act(obs, "pick up the red cube and place it on the blue plate")
            assert torch.get_num_threads() == 2
        policy.close()
    finally:
        torch.set_num_threads(before)
    background = [n for who, n in seen[2:] if who == "sampler"]  # seen[1]: the first chunk, on the caller's thread
    assert seen[0] == ("tick alone", 2) and seen[1] == ("sampler", 2)
    assert background and set(background) == {3}
    assert {n for who, n in seen if who == "tick"} == {1}
    with pytest.raises(ValueError, match="sampler_threads 0 must be at least 1"):
        ProWAMPolicy.from_run(stage2, async_lead=1, sampler_threads=0)


@pytest.mark.parametrize("async_lead", [1, 2])
def test_async_inpainting_fixes_the_next_chunk_to_the_actions_executed_meanwhile(stage2: Path, async_lead: int) -> None:
    """With async_inpaint the chunk sampled async_lead ticks early gets, as its fixed first actions, the
    current chunk's last async_lead (normalised, as the WAM sampled them): the ones the robot executes
    while it samples."""
    policy = ProWAMPolicy.from_run(stage2, n_action_steps=2, async_lead=async_lead, async_inpaint=True)
    h_a, a_dim = policy.cfg.action_horizon, policy.model.progress.encoder.action_dim
    prefixes: list[torch.Tensor | None] = []
    sampled: list[torch.Tensor] = []

    def fake_sample(batch, generator=None, action_prefix=None, **kwargs):  # noqa: ANN001, ANN202
        prefixes.append(action_prefix)
        actions = torch.randn(1, h_a, a_dim, generator=torch.Generator().manual_seed(len(sampled)))
        sampled.append(actions)
        return actions, None, torch.zeros(1)

    policy.model.wam.sample = fake_sample  # type: ignore[method-assign]
    obs = {"observation.images.front": np.zeros((64, 64, 3), np.uint8), "observation.state": np.zeros(9, np.float32)}
    for _ in range(9):
        policy.act(obs, "pick up the red cube and place it on the blue plate")
    policy.close()
    assert prefixes[0] is None and len(prefixes) >= 4  # the episode's first chunk has nothing before it
    for k in range(1, len(prefixes)):
        skip = 0 if k == 1 else async_lead  # chunk k - 1 executes its rows skip .. skip + 1
        previous = sampled[k - 1][0, skip : skip + 2]  # (n_action_steps, A)
        torch.testing.assert_close(prefixes[k], previous[-async_lead:][None], rtol=0, atol=0)
    off = ProWAMPolicy.from_run(stage2, n_action_steps=2, async_lead=async_lead)
    assert not off.async_inpaint
    off.close()
