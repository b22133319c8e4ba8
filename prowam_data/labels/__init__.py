"""Weak labels written into LeRobot datasets: interaction-anchor gate targets, prefix targets."""

from prowam_data.labels.config import GateConfig, LabelConfig, LabelConfigError, load_label_config
from prowam_data.labels.gates import EpisodeLabels, label_episode
from prowam_data.labels.label_gates import GateReport, label_gates
from prowam_data.labels.label_prefix import PrefixReport, label_prefix
from prowam_data.labels.prefix import PrefixConfig, prefix_targets, progress_time

__all__ = [
    "EpisodeLabels",
    "GateConfig",
    "GateReport",
    "LabelConfig",
    "LabelConfigError",
    "PrefixConfig",
    "PrefixReport",
    "label_episode",
    "label_gates",
    "label_prefix",
    "load_label_config",
    "prefix_targets",
    "progress_time",
]
