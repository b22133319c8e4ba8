"""Closed-loop evaluation of a policy on ``prowam/PickPlace-v0`` or any gymnasium env.

Metrics: the success rate, and the cumulative stage completion of the paper's real-world
evaluation, ``S_k`` for k = 1..K = the fraction of episodes that completed stages 1..k, in the
env's order (``info["stages"]``): on ``prowam/PickPlace-v0`` grasp, transport, place (S_1 the grasp
rate, S_3 the success rate); on the multi-step tasks the three of each leg, then rest.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import gymnasium as gym
import numpy as np
from tqdm import tqdm

from prowam_env.errors import EnvError
from prowam_env.pick_place import STAGES
from prowam_env.world import FPS

logger = logging.getLogger(__name__)


class Policy(Protocol):
    """What :func:`rollout` drives: ``reset()`` per episode, then one ``act`` per control step."""

    def reset(self) -> None: ...

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        """An action chunk of shape (k, 8); row 0 is executed now."""
        ...


@dataclass(frozen=True)
class EpisodeOutcome:
    seed: int  # reset(seed=...) of this episode
    task: str  # the instruction
    success: bool
    stages: tuple[bool, ...]  # latched stages in the env's order (grasp, transport, place on the sample task)
    steps: int  # control steps taken (15 Hz)
    first_close_error_mm: float | None = None  # TCP-to-cube distance at the first close command (env's info)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for the default z)."""
    if n < 1 or not 0 <= successes <= n:
        raise EnvError(f"wilson_interval needs 0 <= successes <= n and n >= 1, got {successes} of {n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def cumulative_stage_completion(stages: Sequence[Sequence[bool]]) -> list[float]:
    """S_k for k = 1..K: the fraction of episodes whose stages 1..k all completed."""
    if not stages:
        raise EnvError("cumulative_stage_completion needs at least one episode")
    n_stages = {len(s) for s in stages}
    if len(n_stages) != 1:
        raise EnvError(f"every episode must report the same number of stages, got {sorted(n_stages)}")
    k_max = n_stages.pop()
    return [sum(all(s[:k]) for s in stages) / len(stages) for k in range(1, k_max + 1)]


@dataclass
class RolloutResult:
    episodes: list[EpisodeOutcome]
    stage_names: tuple[str, ...] = STAGES
    video_path: str | None = None  # MP4 of the first episode, if written
    success_rate: float = field(init=False)
    stage_completion: list[float] = field(init=False)  # S_1..S_K

    def __post_init__(self) -> None:
        if not self.episodes:
            raise EnvError("RolloutResult needs at least one episode")
        self.success_rate = sum(e.success for e in self.episodes) / len(self.episodes)
        self.stage_completion = cumulative_stage_completion([e.stages for e in self.episodes])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: aggregates, S_k by name, and the per-episode outcomes."""
        closes = [e.first_close_error_mm for e in self.episodes if e.first_close_error_mm is not None]
        return {
            "episodes": len(self.episodes),
            "success_rate": self.success_rate,
            "success_ci95": list(wilson_interval(sum(e.success for e in self.episodes), len(self.episodes))),
            "stage_completion": {f"S_{k}": s for k, s in enumerate(self.stage_completion, start=1)},
            "stage_names": list(self.stage_names),
            "mean_steps": float(np.mean([e.steps for e in self.episodes])),
            "first_close_error_mm_median": float(np.median(closes)) if closes else None,
            "video_path": self.video_path,
            "per_episode": [{**asdict(e), "stages": list(e.stages)} for e in self.episodes],
        }


def _write_video(path: Path, frames: Sequence[np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h))
    if not writer.isOpened():
        raise EnvError(f"could not open an MP4 writer for {path}")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def rollout(
    env: gym.Env,
    policy: Policy,
    episodes: int,
    seed: int,
    video_path: Path | None = None,
    progress: bool = False,
    start_hold: bool = False,
) -> RolloutResult:
    """Run ``episodes`` episodes (``env.reset(seed=seed + i)``, ``policy.reset()``, then
    ``policy.act(obs, instruction)[0]`` per step until termination or truncation).

    Any gymnasium env works: the instruction is ``env.unwrapped.task`` or ``info["task"]``;
    ``info["stages"]`` (a dict of booleans by stage name, in order) and ``info["is_success"]`` are
    read when the env reports them (missing ones count as not reached); the stage names are the
    env's ``stages`` attribute, else those of the first reset's ``info["stages"]``, else
    grasp / transport / place.

    ``start_hold``: each episode starts with ``policy.reset(hold_action=env.hold_action())`` (the command
    that keeps the robot where it is), for a policy that computes its first chunk while the robot holds."""
    if episodes < 1:
        raise EnvError(f"episodes must be >= 1, got {episodes}")
    task_env = env.unwrapped
    if start_hold and not callable(getattr(task_env, "hold_action", None)):
        raise EnvError(f"start_hold: the env {type(task_env).__name__} has no hold_action() to execute meanwhile")
    action_dim = int(np.prod(env.action_space.shape))  # 8 for prowam/PickPlace-v0
    outcomes: list[EpisodeOutcome] = []
    frames: list[np.ndarray] = []
    names: tuple[str, ...] | None = getattr(task_env, "stages", None)
    for i in tqdm(range(episodes), desc="Rollout", unit="episode", disable=not progress):
        obs, info = env.reset(seed=seed + i)
        if names is None:
            names = tuple(info.get("stages") or STAGES)
        task = str(getattr(task_env, "task", None) or info.get("task", ""))  # the instruction
        if start_hold:
            policy.reset(hold_action=task_env.hold_action())  # type: ignore[call-arg]
        else:
            policy.reset()
        record = video_path is not None and i == 0
        if record:
            frames.append(task_env.render())
        done = False
        steps = 0
        while not done:
            chunk = np.asarray(policy.act(obs, task))
            if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != action_dim:
                raise EnvError(f"policy.act must return an action chunk of shape (k, {action_dim}), got {chunk.shape}")
            obs, _, terminated, truncated, info = env.step(chunk[0])
            steps += 1
            done = terminated or truncated
            if record:
                frames.append(task_env.render())
        stages = tuple(bool(info.get("stages", {}).get(name, False)) for name in names)
        close_m = info.get("first_close_tcp_to_cube_m")
        close_mm = None if close_m is None else 1000.0 * float(close_m)
        outcomes.append(EpisodeOutcome(seed + i, task, bool(info.get("is_success", False)), stages, steps, close_mm))
        logger.info("episode %d (seed %d): success %s, stages %s, %d steps", i, seed + i, stages[-1], stages, steps)
    if video_path is not None:
        _write_video(Path(video_path), frames)
    assert names is not None
    result = RolloutResult(outcomes, tuple(names), video_path=str(video_path) if video_path is not None else None)
    logger.info("rollout: success rate %.3f, S_k %s", result.success_rate, result.stage_completion)
    return result
