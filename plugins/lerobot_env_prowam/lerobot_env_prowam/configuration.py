"""prowam's LeRobot ``EnvConfig``s: ``--env.type=prowam_pickplace``, ``prowam_roundtrip``, ``prowam_stack``."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_env_prowam.env import CAMERA
from prowam_env.pick_place import ACTION_DIM, STATE_DIM
from prowam_env.world import FPS, IMAGE_SIZE


@EnvConfig.register_subclass("prowam_pickplace")
@dataclass
class ProWAMPickPlaceEnv(EnvConfig):
    """``prowam/PickPlace-v0`` for LeRobot: pick the coloured cube and place it on the coloured plate.

    Args:
        task: the gymnasium task name under ``lerobot_env_prowam/`` (one task today).
        fps: the control rate (the dataset's 15 fps).
        episode_length: steps before truncation (``PickPlaceConfig.max_steps``).
        scene_index: the generator episode index drawn by ``reset(seed)`` (scenes differ by seed).
    """

    task: str | None = "PickPlace-v0"
    fps: int = FPS
    episode_length: int = 200
    scene_index: int = 0
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            f"pixels/{CAMERA}": PolicyFeature(type=FeatureType.VISUAL, shape=(IMAGE_SIZE, IMAGE_SIZE, 3)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            f"pixels/{CAMERA}": f"{OBS_IMAGES}.{CAMERA}",
        }
    )

    @property
    def package_name(self) -> str:
        return "lerobot_env_prowam"  # imported by create_envs when the gym id is not registered yet

    @property
    def gym_kwargs(self) -> dict:
        return {"max_steps": self.episode_length, "scene_index": self.scene_index}


def _task_features() -> dict[str, PolicyFeature]:
    return ProWAMPickPlaceEnv().features


@EnvConfig.register_subclass("prowam_roundtrip")
@dataclass
class ProWAMRoundTripEnv(EnvConfig):
    """``prowam/RoundTrip-v0`` for LeRobot: carry the cube to the other plate and back.

    Args:
        task: the gymnasium task name under ``lerobot_env_prowam/``.
        fps: the control rate (the dataset's 15 fps).
        episode_length: steps before truncation (``MultiStepConfig.max_steps``).
        scene_index: the generator episode index drawn by ``reset(seed)``.
        rest_steps: steps without a new grasp after the last place that make a success.
    """

    task: str | None = "RoundTrip-v0"
    fps: int = FPS
    episode_length: int = 500
    scene_index: int = 0
    rest_steps: int = 15
    features: dict[str, PolicyFeature] = field(default_factory=_task_features)
    features_map: dict[str, str] = field(default_factory=lambda: ProWAMPickPlaceEnv().features_map)

    @property
    def package_name(self) -> str:
        return "lerobot_env_prowam"

    @property
    def gym_kwargs(self) -> dict:
        return {"max_steps": self.episode_length, "scene_index": self.scene_index, "rest_steps": self.rest_steps}


@EnvConfig.register_subclass("prowam_stack")
@dataclass
class ProWAMStackEnv(ProWAMRoundTripEnv):
    """``prowam/Stack-v0`` for LeRobot: the first cube onto the plate, then the second onto it (fields as
    :class:`ProWAMRoundTripEnv`)."""

    task: str | None = "Stack-v0"
