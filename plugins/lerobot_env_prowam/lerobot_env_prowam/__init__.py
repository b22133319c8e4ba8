"""prowam's sample-world tasks as LeRobot envs: ``lerobot-eval --env.type=prowam_pickplace`` (also
``prowam_roundtrip``, ``prowam_stack``).

LeRobot imports this distribution at start-up (its name starts with ``lerobot_env_``); importing
it registers the ``prowam_pickplace`` ``EnvConfig`` and the gymnasium id
``lerobot_env_prowam/PickPlace-v0``, which is :class:`~lerobot_env_prowam.env.LeRobotPickPlace`:
``prowam/PickPlace-v0`` with LeRobot's observation conventions (``pixels``: {camera: image},
``agent_pos``), so a policy trained on a dataset ingested from the sample logs
(``observation.images.front``, ``observation.state``, ``action``) sees at evaluation exactly the
keys it was trained on. ``prowam_roundtrip`` and ``prowam_stack`` (``lerobot_env_prowam/RoundTrip-v0``,
``lerobot_env_prowam/Stack-v0``: :class:`~lerobot_env_prowam.env.LeRobotMultiStep`) do the same for the
multi-step tasks.
"""

from __future__ import annotations

import gymnasium as gym

from lerobot_env_prowam.configuration import ProWAMPickPlaceEnv, ProWAMRoundTripEnv, ProWAMStackEnv
from lerobot_env_prowam.env import GYM_ID, TASK_GYM_IDS, LeRobotMultiStep, LeRobotPickPlace

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_env_prowam.env:LeRobotPickPlace")
for _task, _gym_id in TASK_GYM_IDS.items():
    if _gym_id not in gym.registry:
        gym.register(id=_gym_id, entry_point="lerobot_env_prowam.env:LeRobotMultiStep", kwargs={"task": _task})

__all__ = [
    "GYM_ID",
    "TASK_GYM_IDS",
    "LeRobotMultiStep",
    "LeRobotPickPlace",
    "ProWAMPickPlaceEnv",
    "ProWAMRoundTripEnv",
    "ProWAMStackEnv",
]
