"""Parameters of the weak labelers, one dataclass each, read from TOML.

Symbols refer to the paper's appendix "Automatic Weak-Supervision Construction for
Global Modulation" and Sec. 4.2 of the ProWAM paper. Example
(``sample_data/labels.toml`` is a full one)::

    [robot]                     # defaults come from the dataset's prowam metadata
    name = "panda"

    [gates]
    d_pre = 20                  # Delta_pre
    d_post = 20                 # Delta_post

    [[task]]                    # per-task overrides, matched against the instruction
    match = "place .* on"       # regular expression (re.search)
    expected_grasps = 1
    height_band_m = [0.0, 0.06]
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prowam_data.constants import OBS_GRIPPER, OBS_STATE
from prowam_data.tomlconfig import check_keys, dataclass_from

MOTION_MODES = ("auto", "on", "off")
GRIPPER_CLOSED = ("low", "high")


class LabelConfigError(ValueError):
    """A label config that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class GateConfig:
    """Every rule of the interaction-anchor pipeline (paper appendix), with its default."""

    # Temporal expansion: c_tau = 1 on [t - Delta_pre, t + Delta_post] around each anchor.
    d_pre: int = 20  # Delta_pre (frames); paper default 20
    d_post: int = 20  # Delta_post (frames); paper default 20
    # Refinement (paper: "remove short isolated interaction segments and merge small gaps").
    max_gap_frames: int = 10  # gaps of c = 0 up to this length between regions are filled
    min_segment_frames: int = 10  # regions of c = 1 shorter than this (after merging) are removed
    # e^g: gripper open <-> close transitions, binarized with hysteresis.
    gripper_closed: str = "low"  # "low": small value = closed (a width); "high": a closing command/effort
    gripper_low: float = 0.3  # hysteresis: below this fraction of the episode's range counts as low
    gripper_high: float = 0.7  # ... and above this one as high (the band between keeps the last state)
    gripper_thresholds: tuple[float, float] | None = None  # absolute (low, high), instead of the fractions
    gripper_min_range: float = 1e-3  # a signal whose range is below this is unreliable (no transitions)
    gripper_min_hold_frames: int = 3  # a state held shorter than this is flicker, not a transition
    # e^h: end-effector height band, task-dependent (placement, insertion, pouring); off unless set.
    height_band_m: tuple[float, float] | None = None  # world-frame z range of the EE that marks interaction
    # e^m: motion cue from FK end-effector speed; "auto" = only where the gripper signal is missing
    # or unreliable (paper: "used only when reliable gripper signals are unavailable").
    motion: str = "auto"
    motion_stop_speed_mps: float = 0.02  # a speed minimum below this ...
    motion_move_speed_mps: float = 0.05  # ... between motions faster than this is an anchor
    motion_window_frames: int = 30  # how far before/after the minimum the motion is looked for
    # Validity: an episode whose events contradict its task is invalid.
    expected_grasps: int | None = None  # number of closing transitions the task must show
    # Optional label perturbation (paper table "Robustness to Label Perturbation": 5/10/20 %).
    perturb_fraction: float = 0.0  # fraction of valid y^g flipped
    perturb_seed: int = 0

    def __post_init__(self) -> None:
        if self.d_pre < 0 or self.d_post < 0:
            raise ValueError(f"d_pre = {self.d_pre} and d_post = {self.d_post} must be >= 0")
        if self.max_gap_frames < 0 or self.min_segment_frames < 0:
            raise ValueError(
                f"max_gap_frames = {self.max_gap_frames} and min_segment_frames = {self.min_segment_frames} "
                "must be >= 0"
            )
        if self.gripper_closed not in GRIPPER_CLOSED:
            raise ValueError(f"gripper_closed = {self.gripper_closed!r}; expected one of {GRIPPER_CLOSED}")
        if not 0.0 <= self.gripper_low < self.gripper_high <= 1.0:
            raise ValueError(
                f"gripper_low = {self.gripper_low} and gripper_high = {self.gripper_high}: need 0 <= low < high <= 1"
            )
        if self.gripper_thresholds is not None and not self.gripper_thresholds[0] < self.gripper_thresholds[1]:
            raise ValueError(f"gripper_thresholds = {list(self.gripper_thresholds)}: need low < high")
        if self.height_band_m is not None and not self.height_band_m[0] < self.height_band_m[1]:
            raise ValueError(f"height_band_m = {list(self.height_band_m)}: need low < high")
        if self.motion not in MOTION_MODES:
            raise ValueError(f"motion = {self.motion!r}; expected one of {MOTION_MODES}")
        if not self.motion_stop_speed_mps < self.motion_move_speed_mps:
            raise ValueError(
                f"motion_stop_speed_mps = {self.motion_stop_speed_mps} must be below "
                f"motion_move_speed_mps = {self.motion_move_speed_mps}"
            )
        if not 0.0 <= self.perturb_fraction <= 1.0:
            raise ValueError(f"perturb_fraction = {self.perturb_fraction} must be in [0, 1]")
        if self.expected_grasps is not None and self.expected_grasps < 0:
            raise ValueError(f"expected_grasps = {self.expected_grasps} must be >= 0")


@dataclass(frozen=True)
class TaskOverride:
    """Gate parameters for the tasks whose instruction matches ``match``."""

    match: str  # regular expression, searched in the instruction
    overrides: dict[str, Any]

    def applies(self, instruction: str) -> bool:
        return re.search(self.match, instruction) is not None


@dataclass(frozen=True)
class ArmSpec:
    """One arm: which state columns feed its joints, its base pose, its gripper column."""

    joints: tuple[str, ...] = ()  # state names fed to the model's joints, in model order ("" = use the names)
    joint_map: dict[str, str] = field(default_factory=dict)  # state name -> model joint name
    base_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)  # arm base in the world frame (m)
    base_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ... and its roll, pitch, yaw (rad)
    gripper_index: int | None = None  # column of the gripper feature (None: column = arm index)
    name: str = ""  # robot of this arm (default: [robot] name)
    urdf: str = ""
    ee_frame: str = ""
    mjcf: str = ""  # or an MJCF scene file ...
    root_body: str = ""  # ... and the body whose subtree is this arm


@dataclass(frozen=True)
class RobotConfig:
    """Where the kinematics and signals come from (defaults: the dataset's prowam metadata)."""

    name: str = ""  # example-robot-data robot, e.g. "panda"
    urdf: str = ""  # or a URDF path
    mjcf: str = ""  # or an MJCF scene file (MuJoCo XML) ...
    root_body: str = ""  # ... and the body whose subtree is the robot (e.g. Meta-World's "base")
    ee_frame: str = ""  # end-effector frame (default: the registry's)
    state_key: str = OBS_STATE  # proprioception feature (joint positions)
    gripper_key: str = OBS_GRIPPER  # raw gripper width/command per arm ("" = none)


@dataclass(frozen=True)
class LabelConfig:
    gates: GateConfig = GateConfig()
    robot: RobotConfig = RobotConfig()
    arms: tuple[ArmSpec, ...] = ()  # empty: one arm fed by the state names the model knows
    tasks: tuple[TaskOverride, ...] = ()
    path: Path | None = None

    def gates_for(self, instruction: str) -> GateConfig:
        """The gate parameters of one task: defaults, then every matching [[task]] in order."""
        cfg = self.gates
        for task in self.tasks:
            if task.applies(instruction):
                cfg = dataclasses.replace(cfg, **task.overrides)
        return cfg

    def to_json(self) -> dict[str, Any]:
        return {
            "gates": dataclasses.asdict(self.gates),
            "robot": dataclasses.asdict(self.robot),
            "arms": [dataclasses.asdict(a) for a in self.arms],
            "tasks": [{"match": t.match, **t.overrides} for t in self.tasks],
            "path": str(self.path) if self.path else None,
        }


def parse_label_config(table: dict[str, Any], path: Path) -> LabelConfig:
    err = LabelConfigError
    check_keys(err, path, "top level", table, {"gates", "robot", "arm", "task"})
    gates = dataclass_from(GateConfig, table.get("gates", {}), "gates", path, err)
    robot = dataclass_from(RobotConfig, table.get("robot", {}), "robot", path, err)
    arms = tuple(dataclass_from(ArmSpec, a, f"arm {i}", path, err) for i, a in enumerate(table.get("arm", [])))
    tasks = []
    for i, t in enumerate(table.get("task", [])):
        where = f"task {i}"
        if "match" not in t or not isinstance(t["match"], str):
            raise err(f'{path}: [[task]] number {i} needs match = "regular expression"')
        try:
            re.compile(t["match"])
        except re.error as e:
            raise err(f"{path}: [{where}] match = {t['match']!r} is not a regular expression ({e})") from e
        rest = {k: v for k, v in t.items() if k != "match"}
        checked = dataclass_from(GateConfig, rest, where, path, err)  # validates keys, types and values
        tasks.append(TaskOverride(t["match"], {k: getattr(checked, k) for k in rest}))
    return LabelConfig(gates=gates, robot=robot, arms=arms, tasks=tuple(tasks), path=path)


def load_label_config(path: str | Path | None) -> LabelConfig:
    """Read a label config TOML; ``None`` gives the defaults."""
    if path is None:
        return LabelConfig()
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise LabelConfigError(f"{path}: cannot read label config ({e.strerror or e})") from e
    except tomllib.TOMLDecodeError as e:
        raise LabelConfigError(f"{path}: not valid TOML ({e})") from e
    return parse_label_config(table, path)
