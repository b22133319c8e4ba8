"""Feature keys and file names shared by every layer (the dataset contract)."""

from __future__ import annotations

OBS_STATE = "observation.state"
ACTION = "action"
OBS_IMAGES_PREFIX = "observation.images."
OBS_GRIPPER = "observation.gripper"

# prowam's own metadata file inside a LeRobot dataset (next to info.json).
PROWAM_META_FILE = "meta/prowam.json"
PROWAM_META_VERSION = 1

DEFAULT_REPO_PREFIX = "local"
