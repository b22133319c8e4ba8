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

# Label features written by label-gates (prowam.*) ...
EE_POS = "prowam.ee_pos"  # float32, 3 per arm, world frame
EE_SPEED = "prowam.ee_speed"  # float32, 1 per arm
ANCHOR_GRIPPER = "prowam.anchor_gripper"  # e^g
ANCHOR_HEIGHT = "prowam.anchor_height"  # e^h
ANCHOR_MOTION = "prowam.anchor_motion"  # e^m
INTERACTION = "prowam.interaction"  # c_t
GATE_TARGET = "prowam.gate_target"  # y^g = 1 - c_t
GATE_VALID = "prowam.gate_valid"  # validity mask of y^g
GATE_FEATURES = (EE_POS, EE_SPEED, ANCHOR_GRIPPER, ANCHOR_HEIGHT, ANCHOR_MOTION, INTERACTION, GATE_TARGET, GATE_VALID)
# ... and by label-prefix
PROGRESS_TIME = "prowam.progress_time"  # r_t = t / (T - 1)
PREFIX_TARGET = "prowam.prefix_target"  # y_{t,j}, padded to the dataset's largest M
PREFIX_MASK = "prowam.prefix_mask"  # 1 for j <= M of the frame's task
PREFIX_FEATURES = (PROGRESS_TIME, PREFIX_TARGET, PREFIX_MASK)
