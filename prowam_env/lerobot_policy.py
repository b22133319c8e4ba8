"""Any LeRobot policy checkpoint (ACT, Diffusion Policy, prowam, ...) as a :func:`prowam_env.rollout.rollout` policy.

It runs exactly the pipeline of LeRobot's own evaluator (``lerobot-eval``), one observation at a
time: the env observation as tensors (``preprocess_observation``: HWC uint8 images to CHW floats in
[0, 1], a batch axis), the instruction as ``task``, the checkpoint's saved preprocessor (normalisation
with the training dataset's statistics), ``select_action`` (the policy keeps its own action queue),
and the saved postprocessor (unnormalisation). So ``prowam eval`` tables and ``lerobot-eval`` see the
same policy behaviour on the same scenes.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prowam_env.errors import EnvError

logger = logging.getLogger(__name__)


def pretrained_folder(path: Path) -> Path:
    """The ``pretrained_model`` folder of a lerobot-train output, checkpoint or the folder itself."""
    path = Path(path)
    for folder in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (folder / "config.json").is_file() and (folder / "model.safetensors").is_file():
            return folder
    raise EnvError(f"{path}: no LeRobot checkpoint (config.json + model.safetensors) at or under it")


class LeRobotPolicy:
    """``reset()`` / ``act(observation, instruction)`` over a LeRobot ``PreTrainedPolicy`` checkpoint."""

    def __init__(self, checkpoint: Path, device: str = "cpu", seed: int = 0) -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()  # the prowam policy, like lerobot-eval
        folder = pretrained_folder(checkpoint)
        cfg = PreTrainedConfig.from_pretrained(folder)
        cfg.device = device
        self.policy = get_policy_class(cfg.type).from_pretrained(folder, config=cfg)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            cfg, pretrained_path=str(folder), preprocessor_overrides={"device_processor": {"device": device}}
        )
        self.image_keys = [k for k in cfg.input_features if k.startswith("observation.image")]
        self.seed = seed
        self.folder = folder

    @property
    def parameters(self) -> int:
        return sum(p.numel() for p in self.policy.parameters())

    def reset(self) -> None:
        torch.manual_seed(self.seed)  # the sampling noise of diffusion / flow policies, per episode
        self.policy.reset()
        self.preprocessor.reset()
        self.postprocessor.reset()

    def _batch(self, observation: Mapping[str, Any], instruction: str) -> dict[str, Any]:
        batch: dict[str, Any] = {"task": [instruction]}
        for key, value in observation.items():
            x = torch.from_numpy(np.asarray(value))
            if x.dtype == torch.uint8 and x.ndim == 3:  # HWC image -> (1, 3, H, W) in [0, 1]
                x = x.permute(2, 0, 1).float().div(255.0)
            batch[key] = x.float()[None]
        missing = [k for k in self.image_keys if k not in batch]
        if missing:
            raise EnvError(f"observation lacks the policy's camera(s) {missing} (keys: {sorted(observation)})")
        return batch

    @torch.no_grad()
    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """The action (1, A) to execute now, in env units."""
        batch = self.preprocessor(self._batch(observation, instruction))
        action = self.postprocessor(self.policy.select_action(batch))
        return action.cpu().numpy().reshape(1, -1)
