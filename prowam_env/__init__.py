"""Simulation of the sample world: the shared world, the ``prowam/PickPlace-v0`` environment, the
multi-step ``prowam/RoundTrip-v0`` and ``prowam/Stack-v0``, a scripted expert and the rollout
evaluator (success rate and cumulative stage completion S_k)."""

from __future__ import annotations

import gymnasium as gym

from prowam_env.errors import EnvError
from prowam_env.expert import ScriptedExpert
from prowam_env.multi_step import ENV_IDS, MultiStepConfig, MultiStepEnv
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
for _task, _env_id in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point="prowam_env.multi_step:make", kwargs={"task": _task})

__all__ = [
    "ENV_ID",
    "ENV_IDS",
    "STAGES",
    "EnvError",
    "EpisodeOutcome",
    "MultiStepConfig",
    "MultiStepEnv",
    "PickPlaceConfig",
    "PickPlaceEnv",
    "Policy",
    "RolloutResult",
    "ScriptedExpert",
    "cumulative_stage_completion",
    "rollout",
    "wilson_interval",
]
