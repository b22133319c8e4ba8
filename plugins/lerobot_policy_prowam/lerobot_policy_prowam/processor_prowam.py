"""Pre- and post-processors of the ``prowam`` policy: LeRobot's default pipeline.

Pre: rename -> add batch dim -> device -> normalise (``observation.state`` and ``action`` mean/std
from the dataset's ``meta/stats.json``, as ``prowam train --stage wam``; images stay in [0, 1]).
Post: unnormalise the action -> CPU. The steps and their statistics are saved next to the
weights (``policy_preprocessor.json``, ``policy_postprocessor.json`` and their safetensors).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_policy_prowam.configuration_prowam import ProWAMConfig


def make_prowam_pre_post_processors(
    config: ProWAMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """(preprocessor, postprocessor) with the dataset's normalisation statistics."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
