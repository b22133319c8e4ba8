"""The topic-mapping file: which topic and field becomes which LeRobot feature.

A mapping is TOML, read with ``tomllib`` into the dataclasses below and validated
before any log is read. Example (``sample_data/mapping.toml`` is a full one)::

    [dataset]
    fps = 15
    robot_type = "panda"

    [sync]
    max_staleness_s = 0.1     # default for every stream
    stamp = "header"          # "header" (falls back to receive for header-less types) or "receive"

    [task]
    source = "topic"          # "topic" | "metadata" | "fixed"
    topic = "/instruction"

    [robot]                   # used later by label-gates
    name = "panda"

    [features."observation.state"]
    topic = "/joint_states"
    field = "position"
    joints = ["panda_joint1", "panda_joint2"]   # JointState: select by joint name
    interpolation = "linear"

    [features.action]
    topic = "/joint_command"
    field = "data[0:7]"       # slices and indices on array fields

    [features."observation.images.front"]
    topic = "/camera/color/image_raw/compressed"
    width = 128
    height = 128

A feature may also be fed by several sources, concatenated in order (one per arm); each
source takes the keys of a one-topic feature and is synchronised on its own::

    [features."observation.state"]
    sources = [
      { topic = "/left/joint_states", joints = ["left_j1", "left_j2"] },
      { topic = "/right/joint_states", joints = ["right_j1", "right_j2"] },
    ]
    interpolation = "linear"   # feature-level keys are the default of every source

HDF5 episode files name datasets instead of topics (``dataset = "/observations/qpos"``,
or relative to each demo group: ``dataset = "obs/joint_states"``); ``[hdf5]`` gives their
rate, and ``[episodes]`` splits one log into several demonstrations (see docs/mapping.md).
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prowam_data.constants import ACTION, OBS_IMAGES_PREFIX
from prowam_data.tomlconfig import check_keys, dataclass_from, typed

NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
FIELD_RE = re.compile(r"^(?P<name>[a-z_]+)(?:\[(?P<start>-?\d*)(?P<colon>:)?(?P<stop>-?\d*)\])?$")
INTERPOLATIONS = ("hold", "linear", "nearest")
STAMPS = ("header", "receive")
TASK_SOURCES = ("topic", "metadata", "attribute", "fixed")  # attribute: an HDF5 attribute (same as metadata)
DERIVES = ("next_state",)
FLIPS = ("", "vertical", "horizontal", "both")
SPLITS = ("", "topic", "gap")
# keys of a feature that are not keys of one of its sources
FEATURE_ONLY_KEYS = {"sources", "derive", "width", "height", "flip"}
# keys of a feature that every source without its own value inherits
INHERITED_KEYS = ("interpolation", "stamp", "max_staleness_s", "scale")


class MappingError(ValueError):
    """A mapping file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class FieldSelector:
    """``field = "data[0:7]"``: a message field, optionally indexed or sliced."""

    name: str
    start: int | None = None
    stop: int | None = None
    is_index: bool = False  # "data[3]" selects one value

    @classmethod
    def parse(cls, text: str) -> FieldSelector:
        m = FIELD_RE.match(text.strip())
        if m is None:
            raise ValueError(f"field selector {text!r} is not NAME, NAME[i] or NAME[a:b]")
        start, stop = m["start"], m["stop"]
        if m["colon"] is None:
            if start in (None, ""):
                if text.strip().endswith("]"):
                    raise ValueError(f"field selector {text!r} has an empty index")
                return cls(m["name"])
            return cls(m["name"], int(start), None, True)
        return cls(m["name"], int(start) if start else None, int(stop) if stop else None)

    def apply(self, values: Any) -> Any:
        if self.is_index:
            return values[self.start : self.start + 1 if self.start != -1 else None]
        if self.start is None and self.stop is None:
            return values
        return values[self.start : self.stop]

    def __str__(self) -> str:
        if self.is_index:
            return f"{self.name}[{self.start}]"
        if self.start is None and self.stop is None:
            return self.name
        return f"{self.name}[{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}]"


@dataclass(frozen=True)
class FeatureMap:
    """One LeRobot feature fed by one topic (or HDF5 dataset), or by several ``sources``."""

    key: str  # LeRobot feature name, e.g. "observation.state"
    topic: str = ""
    dataset: str = ""  # HDF5 files: a dataset path instead of a topic
    field: str = ""  # "" picks the type's default field (position / data / pose)
    joints: tuple[str, ...] = ()  # JointState: select by name, in this order
    names: tuple[str, ...] = ()  # names written to the feature (defaults: joints, or key_i)
    scale: float = 1.0  # unit scale applied to numeric values
    interpolation: str = "hold"  # numeric streams: hold | linear (images: always nearest)
    stamp: str | None = None  # None: the [sync] default
    max_staleness_s: float | None = None  # None: the [sync] default
    width: int = 0  # images: output size (0 keeps the source size)
    height: int = 0
    derive: str = ""  # "next_state": action_t = state_{t+1}, for logs with no command topic
    flip: str = ""  # images: "vertical", "horizontal" or "both" (robomimic / LIBERO store them upside down)
    sources: tuple[FeatureMap, ...] = ()  # several sources, concatenated in order (each a FeatureMap)

    @property
    def stream(self) -> str:
        """The topic, or the HDF5 dataset, this (one-source) feature reads."""
        return self.topic or self.dataset

    @property
    def parts(self) -> tuple[FeatureMap, ...]:
        """The sources of the feature, in order: itself when it has one."""
        return self.sources or (self,)

    @property
    def is_image(self) -> bool:
        return self.key.startswith(OBS_IMAGES_PREFIX)

    @property
    def selector(self) -> FieldSelector:
        return FieldSelector.parse(self.field) if self.field else FieldSelector("")


@dataclass(frozen=True)
class TaskSource:
    source: str = "fixed"  # topic | metadata | fixed
    topic: str = ""  # source = "topic": first message of a String topic
    key: str = ""  # source = "metadata": key of the log's metadata (ROS2 custom_data, MCAP metadata)
    text: str = ""  # source = "fixed", or the fallback for the others


@dataclass(frozen=True)
class RobotSpec:
    """What label-gates needs later: a robot by name or a URDF."""

    name: str = ""  # example-robot-data name, e.g. "panda"
    urdf: str = ""  # or a URDF path (relative to the mapping file)
    ee_frame: str = ""  # end-effector frame; default from the registry
    arms: int = 1


@dataclass(frozen=True)
class Hdf5Spec:
    """``[hdf5]``: how HDF5 episode files are read (their rows carry no stamps)."""

    rate_hz: float = 0.0  # recording rate of the rows; 0: what the file records (robomimic env_args control_freq)
    mask: str = ""  # robomimic / LIBERO: only the demos listed in mask/<name> (e.g. "train")
    success_only: bool = False  # skip demos whose recorded success flag is false


@dataclass(frozen=True)
class EpisodeSplit:
    """``[episodes]``: several demonstrations in one log, each its own episode ``<log>#<k>``."""

    split: str = ""  # "" (one episode per log) | "topic" (a marker topic) | "gap" (a pause in a topic)
    topic: str = ""  # split = "topic": std_msgs/String or Bool marker; "gap": the topic whose gaps split
    start: str = "start"  # String marker: the text that starts a demonstration ...
    stop: str = "stop"  # ... and the one that ends it (Bool markers: rising / falling edges)
    min_gap_s: float = 1.0  # split = "gap": a pause at least this long between two messages


@dataclass(frozen=True)
class VideoSpec:
    vcodec: str = "libsvtav1"  # LeRobot's default codec
    crf: int = 30  # LeRobot's default quality
    g: int = 2  # GOP size, LeRobot's default (frames are random-accessed in training)


@dataclass(frozen=True)
class Mapping:
    path: Path
    fps: int
    features: tuple[FeatureMap, ...]
    task: TaskSource
    robot: RobotSpec = RobotSpec()
    video: VideoSpec = VideoSpec()
    hdf5: Hdf5Spec = Hdf5Spec()
    episodes: EpisodeSplit = EpisodeSplit()
    robot_type: str = ""
    stamp: str = "header"  # default stamp source
    max_staleness_s: float = 0.1  # default for every stream
    raw: dict[str, Any] = field(default_factory=dict, compare=False)  # the TOML as read

    def stamp_of(self, feat: FeatureMap) -> str:
        return feat.stamp or self.stamp

    def staleness_ns(self, feat: FeatureMap) -> int:
        s = self.max_staleness_s if feat.max_staleness_s is None else feat.max_staleness_s
        return int(round(s * 1e9))

    @property
    def topics(self) -> list[str]:
        """Every topic (or HDF5 dataset) the mapping reads, sorted, without duplicates."""
        found = {p.stream for f in self.features for p in f.parts if p.stream}
        if self.task.source == "topic":
            found.add(self.task.topic)
        return sorted(found)

    def feature(self, key: str) -> FeatureMap | None:
        return next((f for f in self.features if f.key == key), None)


def _check_keys(where: str, table: dict[str, Any], allowed: set[str], path: Path) -> None:
    check_keys(MappingError, path, where, table, allowed)


def _typed(path: Path, where: str, key: str, value: Any, kind: Any) -> Any:
    return typed(MappingError, path, where, key, value, kind)


def _dataclass_from(cls: type, table: dict[str, Any], where: str, path: Path, **fixed: Any) -> Any:
    return dataclass_from(cls, table, where, path, MappingError, **fixed)


def _validate_feature(feat: FeatureMap, path: Path) -> None:
    where = f'features."{feat.key}"'
    if not NAME_RE.match(feat.key):
        raise MappingError(f"{path}: feature name {feat.key!r} must match [A-Za-z0-9_.-]+")
    if feat.derive:
        if feat.derive not in DERIVES:
            raise MappingError(f"{path}: [{where}] derive = {feat.derive!r}; expected one of {DERIVES}")
        if feat.key != ACTION:
            raise MappingError(f"{path}: [{where}] derive is only for {ACTION!r}")
        if feat.stream or feat.sources:
            what = "sources" if feat.sources else f"topic/dataset {feat.stream!r}"
            raise MappingError(f"{path}: [{where}] has both {what} and derive = {feat.derive!r}")
        return
    if feat.sources:
        if feat.is_image:
            raise MappingError(f"{path}: [{where}] images take one topic, not sources")
        if feat.width or feat.height or feat.flip:
            raise MappingError(f"{path}: [{where}] width/height/flip are only for {OBS_IMAGES_PREFIX}<camera> features")
        for i, part in enumerate(feat.sources):
            _validate_source(part, f"{where}.sources[{i}]", path)
        return
    if feat.flip not in FLIPS:
        raise MappingError(f"{path}: [{where}] flip = {feat.flip!r}; expected one of {FLIPS[1:]}")
    if feat.flip and not feat.is_image:
        raise MappingError(f"{path}: [{where}] flip is only for {OBS_IMAGES_PREFIX}<camera> features")
    _validate_source(feat, where, path)
    if feat.is_image:
        cam = feat.key[len(OBS_IMAGES_PREFIX) :]
        if not cam or "." in cam:
            raise MappingError(f"{path}: [{where}] camera name {cam!r} must be one word after {OBS_IMAGES_PREFIX!r}")
        if (feat.width > 0) != (feat.height > 0) or feat.width < 0 or feat.height < 0:
            raise MappingError(
                f"{path}: [{where}] width = {feat.width} and height = {feat.height}: set both > 0, or neither"
            )
        if feat.joints or feat.field:
            raise MappingError(f"{path}: [{where}] images take no field or joints")
    elif feat.width or feat.height:
        raise MappingError(f"{path}: [{where}] width/height are only for {OBS_IMAGES_PREFIX}<camera> features")


def _validate_source(feat: FeatureMap, where: str, path: Path) -> None:
    """The keys every source has (a one-topic feature is its own source)."""
    if feat.topic and feat.dataset:
        raise MappingError(f"{path}: [{where}] has both topic = {feat.topic!r} and dataset = {feat.dataset!r}")
    if not feat.stream:
        raise MappingError(f'{path}: [{where}] needs topic = "/some/topic" (or dataset = "/hdf5/dataset")')
    if feat.field:
        try:
            FieldSelector.parse(feat.field)
        except ValueError as err:
            raise MappingError(f"{path}: [{where}] {err}") from err
    if feat.interpolation not in INTERPOLATIONS:
        raise MappingError(
            f"{path}: [{where}] interpolation = {feat.interpolation!r}; expected one of {INTERPOLATIONS}"
        )
    if feat.stamp is not None and feat.stamp not in STAMPS:
        raise MappingError(f"{path}: [{where}] stamp = {feat.stamp!r}; expected one of {STAMPS}")
    if feat.max_staleness_s is not None and feat.max_staleness_s <= 0:
        raise MappingError(f"{path}: [{where}] max_staleness_s = {feat.max_staleness_s} must be > 0")
    if feat.names and feat.joints and len(feat.names) != len(feat.joints):
        raise MappingError(f"{path}: [{where}] names has {len(feat.names)} entries but joints has {len(feat.joints)}")
    if len(set(feat.joints)) != len(feat.joints):
        raise MappingError(f"{path}: [{where}] joints lists a joint twice")


def _feature_from(key: str, table: dict[str, Any], path: Path) -> FeatureMap:
    """A ``[features."KEY"]`` table, with its ``sources`` (each inherits the feature's defaults)."""
    where = f'features."{key}"'
    if "sources" not in table:
        return _dataclass_from(FeatureMap, table, where, path, key=key)
    raw = table["sources"]
    if not isinstance(raw, list) or not raw or not all(isinstance(s, dict) for s in raw):
        raise MappingError(f"{path}: [{where}] sources = {raw!r} should be a non-empty list of tables")
    if clash := sorted(k for k in ("topic", "dataset", "field", "joints", "names") if k in table):
        raise MappingError(f"{path}: [{where}] has sources and {', '.join(clash)}; put them in each source")
    parts = []
    for i, src in enumerate(raw):
        here = f"{where}.sources[{i}]"
        if forbidden := sorted(FEATURE_ONLY_KEYS & set(src)):
            raise MappingError(f"{path}: [{here}] {', '.join(forbidden)} belongs to the feature, not a source")
        inherited = {k: table[k] for k in INHERITED_KEYS if k in table and k not in src}
        parts.append(_dataclass_from(FeatureMap, {**inherited, **src}, here, path, key=key))
    rest = {k: v for k, v in table.items() if k != "sources"}
    return _dataclass_from(FeatureMap, rest, where, path, key=key, sources=tuple(parts))


def parse_mapping(table: dict[str, Any], path: Path) -> Mapping:
    """Validate a mapping already read from TOML (``path`` is used in messages)."""
    sections = ("dataset", "sync", "task", "robot", "video", "hdf5", "episodes", "features")
    _check_keys("top level", table, set(sections), path)
    for section in sections:
        if section in table and not isinstance(table[section], dict):
            raise MappingError(f"{path}: [{section}] must be a table")
    dataset = table.get("dataset", {})
    _check_keys("dataset", dataset, {"fps", "robot_type"}, path)
    if "fps" not in dataset:
        raise MappingError(f"{path}: [dataset] fps is required (the frame rate of the dataset grid)")
    fps = _typed(path, "dataset", "fps", dataset["fps"], int)
    if not 1 <= fps <= 1000:
        raise MappingError(f"{path}: [dataset] fps = {fps} must be in 1..1000")
    robot_type = _typed(path, "dataset", "robot_type", dataset.get("robot_type", ""), str)

    sync = table.get("sync", {})
    _check_keys("sync", sync, {"stamp", "max_staleness_s"}, path)
    stamp = _typed(path, "sync", "stamp", sync.get("stamp", "header"), str)
    if stamp not in STAMPS:
        raise MappingError(f"{path}: [sync] stamp = {stamp!r}; expected one of {STAMPS}")
    staleness = _typed(path, "sync", "max_staleness_s", sync.get("max_staleness_s", 0.1), float)
    if staleness <= 0:
        raise MappingError(f"{path}: [sync] max_staleness_s = {staleness} must be > 0")

    task = _dataclass_from(TaskSource, table.get("task", {}), "task", path)
    if task.source not in TASK_SOURCES:
        raise MappingError(f"{path}: [task] source = {task.source!r}; expected one of {TASK_SOURCES}")
    if task.source == "topic" and not task.topic:
        raise MappingError(f'{path}: [task] source = "topic" needs topic = "/instruction"')
    if task.source in ("metadata", "attribute") and not task.key:
        raise MappingError(f'{path}: [task] source = "{task.source}" needs key = "..."')
    if task.source == "fixed" and not task.text:
        raise MappingError(f'{path}: [task] source = "fixed" needs text = "..."')
    robot = _dataclass_from(RobotSpec, table.get("robot", {}), "robot", path)
    if robot.name and robot.urdf:
        raise MappingError(f"{path}: [robot] has both name = {robot.name!r} and urdf = {robot.urdf!r}; pick one")
    video = _dataclass_from(VideoSpec, table.get("video", {}), "video", path)
    hdf5 = _dataclass_from(Hdf5Spec, table.get("hdf5", {}), "hdf5", path)
    if hdf5.rate_hz < 0:
        raise MappingError(f"{path}: [hdf5] rate_hz = {hdf5.rate_hz} must be > 0 (or 0: the file's own rate)")
    episodes = _dataclass_from(EpisodeSplit, table.get("episodes", {}), "episodes", path)
    if episodes.split not in SPLITS:
        raise MappingError(f"{path}: [episodes] split = {episodes.split!r}; expected one of {SPLITS[1:]}")
    if episodes.split == "topic" and not episodes.topic:
        raise MappingError(f'{path}: [episodes] split = "topic" needs topic = "/marker"')
    if episodes.split == "topic" and episodes.start == episodes.stop:
        raise MappingError(f"{path}: [episodes] start and stop are both {episodes.start!r}")
    if episodes.split == "gap" and episodes.min_gap_s <= 0:
        raise MappingError(f"{path}: [episodes] min_gap_s = {episodes.min_gap_s} must be > 0")

    feats_table = table.get("features", {})
    feats: list[FeatureMap] = []
    for key, sub in feats_table.items():
        if not isinstance(sub, dict):
            raise MappingError(f'{path}: [features."{key}"] must be a table')
        feat = _feature_from(key, sub, path)
        _validate_feature(feat, path)
        feats.append(feat)
    if not any(not f.is_image and not f.derive for f in feats):
        raise MappingError(f"{path}: [features] maps no numeric stream (e.g. observation.state)")
    derived = [f for f in feats if f.derive]
    if derived and not any(f.key == "observation.state" for f in feats):
        raise MappingError(f'{path}: action derive = "next_state" needs an observation.state feature')
    kinds = {"topic" if p.topic else "dataset" for f in feats for p in f.parts if p.stream}
    if len(kinds) > 1:
        raise MappingError(f"{path}: [features] mixes topic = and dataset = (a log is either a bag or an HDF5 file)")
    if episodes.split == "gap" and not episodes.topic and "observation.state" not in {f.key for f in feats}:
        raise MappingError(f'{path}: [episodes] split = "gap" needs topic = "..." (or an observation.state feature)')
    return Mapping(
        path=path,
        fps=fps,
        features=tuple(feats),
        task=task,
        robot=robot,
        video=video,
        hdf5=hdf5,
        episodes=episodes,
        robot_type=robot_type or robot.name,
        stamp=stamp,
        max_staleness_s=staleness,
        raw=table,
    )


def load_mapping(path: str | Path) -> Mapping:
    """Read and validate a mapping TOML file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise MappingError(f"{path}: cannot read mapping ({err.strerror or err})") from err
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise MappingError(f"{path}: not valid TOML ({err})") from err
    return parse_mapping(table, path)
