"""prowam's sample task as a LeRobot env: ``lerobot-eval --env.type=prowam_pickplace``.

LeRobot imports this distribution at start-up (its name starts with ``lerobot_env_``); importing
it registers the ``prowam_pickplace`` ``EnvConfig`` and the gymnasium id
``lerobot_env_prowam/PickPlace-v0``, which is :class:`~lerobot_env_prowam.env.LeRobotPickPlace`:
``prowam/PickPlace-v0`` with LeRobot's observation conventions (``pixels``: {camera: image},
``agent_pos``), so a policy trained on a dataset ingested from the sample logs
(``observation.images.front``, ``observation.state``, ``action``) sees at evaluation exactly the
keys it was trained on.
"""

from __future__ import annotations

import gymnasium as gym

from lerobot_env_prowam.configuration import ProWAMPickPlaceEnv
from lerobot_env_prowam.env import GYM_ID, LeRobotPickPlace

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_env_prowam.env:LeRobotPickPlace")

__all__ = ["GYM_ID", "LeRobotPickPlace", "ProWAMPickPlaceEnv"]
