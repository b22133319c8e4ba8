"""Simulation of the sample task: the shared world, the ``prowam/PickPlace-v0`` environment, a
scripted expert and the rollout evaluator (success rate and cumulative stage completion S_k)."""

from __future__ import annotations

import gymnasium as gym

from prowam_env.errors import EnvError
from prowam_env.expert import ScriptedExpert
from prowam_env.pick_place import ENV_ID, STAGES, PickPlaceConfig, PickPlaceEnv
from prowam_env.rollout import (
    EpisodeOutcome,
    Policy,
    RolloutResult,
    cumulative_stage_completion,
    rollout,
    wilson_interval,
)

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="prowam_env.pick_place:PickPlaceEnv")

__all__ = [
    "ENV_ID",
    "STAGES",
    "EnvError",
    "EpisodeOutcome",
    "PickPlaceConfig",
    "PickPlaceEnv",
    "Policy",
    "RolloutResult",
    "ScriptedExpert",
    "cumulative_stage_completion",
    "rollout",
    "wilson_interval",
]
