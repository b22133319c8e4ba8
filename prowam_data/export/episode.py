"""One log -> one synchronised episode: mapped streams, the frame grid, the task text.

The reader is read twice: once for every numeric stream and the image stamps
(nothing but stamps of images is kept, and readers that can skip image bytes do),
then once more for the image topics,
where only the images picked for the grid are decoded (see :func:`iter_frames`).
Memory is therefore bounded by the numeric data plus a few images per camera.

A feature with several sources gets one stream per source, each synchronised and
checked for staleness on its own, and their values are concatenated in order on the
grid. ``window`` (receive times ``[start, end)``) cuts one demonstration out of a log
that holds several.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prowam_data.constants import ACTION, OBS_STATE
from prowam_data.mapping import FeatureMap, FieldSelector, Mapping
from prowam_data.readers import (
    ArrayRecord,
    ImageRecord,
    JointStateRecord,
    LogReader,
    PoseRecord,
    Record,
    StringRecord,
    decode_image,
    resize_image,
)
from prowam_data.sync import Resampled, Stream, SyncError, SyncReport, resample

logger = logging.getLogger(__name__)

POSE_FIELDS = {"pose": slice(0, 7), "position": slice(0, 3), "orientation": slice(3, 7)}
JOINT_FIELDS = ("position", "velocity", "effort")


class EpisodeError(ValueError):
    """A log that does not fit its mapping (the message names the topic and the problem)."""


@dataclass
class _NumericCollector:
    """Turns the records of one topic into (t_ns, values) for one feature."""

    feat: FeatureMap
    stamp: str
    t_ns: list[int] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)
    names: tuple[str, ...] = ()
    _joint_index: dict[tuple[str, ...], np.ndarray] = field(default_factory=dict)

    def _stamp(self, rec: Record) -> int:
        if self.stamp == "header" and rec.header_t_ns is not None:
            return rec.header_t_ns
        return rec.t_ns

    def _joint_values(self, rec: JointStateRecord, i: int) -> np.ndarray:
        sel = self.feat.selector
        name = sel.name or "position"
        if name not in JOINT_FIELDS:
            raise EpisodeError(f"{rec.topic}: JointState has no field {name!r} (fields: {', '.join(JOINT_FIELDS)})")
        values = getattr(rec, name)
        if len(values) != len(rec.name) and (self.feat.joints or len(values)):
            raise EpisodeError(
                f"{rec.topic}: wrong dimensions at message {i}: "
                f"{len(values)} {name} values for {len(rec.name)} joint names"
            )
        if self.feat.joints:
            idx = self._joint_index.get(rec.name)
            if idx is None:
                missing = [j for j in self.feat.joints if j not in rec.name]
                if missing:
                    raise EpisodeError(
                        f"{rec.topic}: message {i} lacks joint{'s' if len(missing) > 1 else ''} "
                        f"{', '.join(missing)} (has: {', '.join(rec.name) or 'none'})"
                    )
                idx = np.array([rec.name.index(j) for j in self.feat.joints])
                self._joint_index[rec.name] = idx
            if not self.names:
                self.names = self.feat.joints
            return values[idx]
        if not self.names:
            self.names = tuple(sel.apply(list(rec.name)))
        return sel.apply(values)

    def add(self, rec: Record, i: int) -> None:
        sel = self.feat.selector
        if isinstance(rec, JointStateRecord):
            values = self._joint_values(rec, i)
        elif isinstance(rec, ArrayRecord):
            if sel.name not in ("", "data"):
                raise EpisodeError(f"{rec.topic}: array messages have field 'data', not {sel.name!r}")
            values = sel.apply(rec.values)
        elif isinstance(rec, PoseRecord):
            part = POSE_FIELDS.get(sel.name or "pose")
            if part is None:
                raise EpisodeError(f"{rec.topic}: pose messages have fields {', '.join(POSE_FIELDS)}, not {sel.name!r}")
            values = FieldSelector("", sel.start, sel.stop, sel.is_index).apply(rec.values[part])
        else:
            kind = "an image" if isinstance(rec, ImageRecord) else "a String"
            raise EpisodeError(f"{rec.topic} is {kind} topic; feature {self.feat.key} needs numeric values")
        values = np.asarray(values, dtype=np.float64) * self.feat.scale
        if self.rows and len(values) != len(self.rows[0]):
            raise EpisodeError(
                f"{rec.topic}: wrong dimensions at message {i}: {len(values)} values for {self.feat.key}, "
                f"earlier messages gave {len(self.rows[0])}"
            )
        if len(values) == 0:
            raise EpisodeError(f"{rec.topic}: field selector {sel} gives no values for {self.feat.key} at message {i}")
        self.t_ns.append(self._stamp(rec))
        self.rows.append(values)

    def stream(self, mapping: Mapping, key: str) -> Stream:
        values = np.stack(self.rows) if self.rows else np.zeros((0, 0))
        return Stream(
            key=key,
            topic=self.feat.stream,
            t_ns=np.asarray(self.t_ns, dtype=np.int64),
            values=values,
            interpolation=self.feat.interpolation,
            max_staleness_ns=mapping.staleness_ns(self.feat),
        )


@dataclass
class Episode:
    """A synchronised episode, ready for the exporter."""

    source: Path
    task: str
    grid_t_ns: np.ndarray  # int64 (K,) kept frame times
    numeric: dict[str, np.ndarray]  # feature -> float32 (K, D)
    names: dict[str, list[str]]  # feature -> value names
    image_index: dict[str, np.ndarray]  # camera feature -> int64 (K,) source message index
    report: SyncReport
    action_source: str
    window: tuple[int, int] | None = None  # receive-time span [start, end) cut from the log

    @property
    def num_frames(self) -> int:
        return len(self.grid_t_ns)


def _task_text(reader: LogReader, mapping: Mapping, strings: list[StringRecord]) -> str:
    task = mapping.task
    if task.source == "topic":
        texts = [s.text.strip() for s in strings if s.text.strip()]
        if texts:
            if len(set(texts)) > 1:
                logger.warning(
                    "%s: %s carries %d different texts; using the first", reader.path, task.topic, len(set(texts))
                )
            return texts[0]
    elif task.source in ("metadata", "attribute"):
        text = reader.metadata().get(task.key, "").strip()
        if text:
            return text
    if task.text:
        return task.text
    where = f"topic {task.topic}" if task.source == "topic" else f"{task.source} key {task.key!r}"
    raise EpisodeError(f"no task text: {where} is empty and [task] text gives no fallback")


def stream_key(feat: FeatureMap, i: int) -> str:
    """The sync report's name of source ``i`` of ``feat`` (the feature key when it has one)."""
    return feat.key if not feat.sources else f"{feat.key}[{i}]"


def in_window(rec: Record, window: tuple[int, int] | None) -> bool:
    return window is None or window[0] <= rec.t_ns < window[1]


def _task_strings(strings: list[StringRecord], window: tuple[int, int] | None) -> list[StringRecord]:
    """The task texts of one demonstration: the last one sent before it starts, then those inside it."""
    if window is None:
        return strings
    before = [s for s in strings if s.t_ns < window[0]]
    inside = [s for s in strings if in_window(s, window)]
    return before[-1:] + inside


def read_episode(reader: LogReader, mapping: Mapping, window: tuple[int, int] | None = None) -> Episode:
    """First pass over a log: every mapped stream, synchronised onto the grid.

    ``window``: only records received in ``[start, end)`` (one demonstration of several).
    """
    numeric = [f for f in mapping.features if not f.is_image and not f.derive]
    cameras = [f for f in mapping.features if f.is_image]
    collectors: dict[str, list[tuple[str, _NumericCollector]]] = {}  # stream -> (sync key, collector)
    for f in numeric:
        for i, part in enumerate(f.parts):
            col = _NumericCollector(part, mapping.stamp_of(part))
            collectors.setdefault(part.stream, []).append((stream_key(f, i), col))
    image_t: dict[str, list[int]] = {f.stream: [] for f in cameras}
    image_stamp = {f.stream: mapping.stamp_of(f) for f in cameras}
    strings: list[StringRecord] = []
    counts: dict[str, int] = {}
    for rec in reader.messages(mapping.topics, stamps_only=sorted(image_t)):  # images: stamps only here
        if mapping.task.source == "topic" and rec.topic == mapping.task.topic:
            if not isinstance(rec, StringRecord):
                raise EpisodeError(f"task topic {rec.topic} is not a std_msgs/String topic")
            strings.append(rec)
        if not in_window(rec, window):
            continue
        i = counts.get(rec.topic, 0)
        counts[rec.topic] = i + 1
        for _, col in collectors.get(rec.topic, ()):
            col.add(rec, i)
        if rec.topic in image_t:
            if not isinstance(rec, ImageRecord):
                raise EpisodeError(f"{rec.topic} is not an image topic (camera features need Image or CompressedImage)")
            use_header = image_stamp[rec.topic] == "header" and rec.header_t_ns is not None
            image_t[rec.topic].append(rec.header_t_ns if use_header else rec.t_ns)
    streams = [col.stream(mapping, key) for cols in collectors.values() for key, col in cols]
    streams += [
        Stream(f.key, f.stream, np.asarray(image_t[f.stream], dtype=np.int64), None, "nearest", mapping.staleness_ns(f))
        for f in cameras
    ]
    task = _task_text(reader, mapping, _task_strings(strings, window))
    grid, resampled, report = resample(streams, mapping.fps)
    if report.kept_frames < 2:
        raise SyncError(
            f"only {report.kept_frames} of {report.grid_frames} frames have fresh data for every stream "
            f"({'; '.join(f'{n} {r}' for r, n in report.dropped.items()) or 'log too short'})"
        )
    by_key: dict[str, Resampled] = {r.key: r for r in resampled}
    cols_by_key = {key: col for cols in collectors.values() for key, col in cols}
    values: dict[str, np.ndarray] = {}
    names: dict[str, list[str]] = {}
    for f in numeric:
        keys = [stream_key(f, i) for i in range(len(f.parts))]
        values[f.key] = np.concatenate([by_key[k].values for k in keys], axis=1).astype(np.float32)  # (K, D)
        names[f.key] = _feature_names(f, [cols_by_key[k] for k in keys])
    action = mapping.feature(ACTION)
    action_source = ""
    if action is not None and not action.derive:
        action_source = "topic " + ", ".join(p.stream for p in action.parts)
        if action.parts[0].dataset:
            action_source = "dataset " + ", ".join(p.stream for p in action.parts)
    if action is not None and action.derive:
        state = values[OBS_STATE]
        values[ACTION] = np.concatenate([state[1:], state[-1:]], axis=0)  # a_t = s_{t+1}; last frame holds
        names[ACTION] = names[OBS_STATE]
        action_source = "derived: next observation.state (last frame repeats)"
    return Episode(
        source=reader.path,
        task=task,
        grid_t_ns=grid,
        numeric=values,
        names=names,
        image_index={f.key: by_key[f.key].index for f in cameras},
        report=report,
        action_source=action_source,
        window=window,
    )


def _feature_names(feat: FeatureMap, cols: list[_NumericCollector]) -> list[str]:
    """Names of a feature's values: each source's own, in order; they must not repeat."""
    if len(cols) == 1:
        return _value_names(cols[0])
    tail = feat.key.rsplit(".", 1)[-1]
    names: list[str] = []
    for i, col in enumerate(cols):
        dim = len(col.rows[0])
        if col.feat.names or (len(col.names) == dim and all(col.names)):
            names += _value_names(col)
        else:
            names += [f"{tail}_{i}"] if dim == 1 else [f"{tail}_{i}_{j}" for j in range(dim)]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise EpisodeError(
            f"{feat.key}: its sources give the value name{'s' if len(twice) > 1 else ''} {', '.join(twice)} "
            "more than once; set names = [...] on the sources"
        )
    return names


def _value_names(col: _NumericCollector) -> list[str]:
    dim = len(col.rows[0])
    if col.feat.names:
        if len(col.feat.names) != dim:
            raise EpisodeError(
                f"{col.feat.stream}: names lists {len(col.feat.names)} entries but {col.feat.key} has {dim} values"
            )
        return list(col.feat.names)
    if len(col.names) == dim and all(col.names):
        return list(col.names)
    return [f"{col.feat.key.rsplit('.', 1)[-1]}_{i}" for i in range(dim)]


def iter_frames(reader: LogReader, mapping: Mapping, episode: Episode) -> Iterator[dict[str, np.ndarray]]:
    """Second pass: yields each kept frame's features, decoding only the images it uses.

    Frames come out in order as soon as every camera's image for them has been
    read; each decoded image is kept only until its last frame has been emitted.
    """
    cameras = [f for f in mapping.features if f.is_image]
    wanted: dict[str, dict[int, list[int]]] = {}  # topic -> source index -> frames
    for f in cameras:
        per = wanted.setdefault(f.stream, {})
        for k, j in enumerate(episode.image_index[f.key].tolist()):
            per.setdefault(j, []).append(k)
    feats_of_topic: dict[str, list[FeatureMap]] = {}
    for f in cameras:
        feats_of_topic.setdefault(f.stream, []).append(f)
    ready: dict[str, dict[int, np.ndarray]] = {f.key: {} for f in cameras}
    next_k = 0
    counts: dict[str, int] = {}

    def frame(k: int) -> dict[str, np.ndarray]:
        out = {key: vals[k] for key, vals in episode.numeric.items()}
        for f in cameras:
            out[f.key] = ready[f.key].pop(k)
        return out

    if cameras:
        for rec in reader.messages(sorted(wanted)):
            if not in_window(rec, episode.window):
                continue
            i = counts.get(rec.topic, 0)
            counts[rec.topic] = i + 1
            frames = wanted[rec.topic].get(i)
            if frames is None:
                continue
            assert isinstance(rec, ImageRecord)
            img = decode_image(rec, str(reader.path))
            for f in feats_of_topic[rec.topic]:
                out = flip_image(img, f.flip)
                out = resize_image(out, f.width, f.height) if f.width else out
                for k in frames:
                    ready[f.key][k] = out
            while next_k < episode.num_frames and all(next_k in ready[f.key] for f in cameras):
                yield frame(next_k)
                next_k += 1
    while next_k < episode.num_frames:
        missing = [f.key for f in cameras if next_k not in ready[f.key]]
        if missing:
            raise EpisodeError(f"images for frame {next_k} of {', '.join(missing)} vanished on the second read")
        yield frame(next_k)
        next_k += 1


def flip_image(img: np.ndarray, flip: str) -> np.ndarray:
    """``flip`` = "vertical" (rows reversed), "horizontal" (columns), "both" (180 degrees) or ""."""
    if flip == "vertical":
        return np.ascontiguousarray(img[::-1])
    if flip == "horizontal":
        return np.ascontiguousarray(img[:, ::-1])
    if flip == "both":
        return np.ascontiguousarray(img[::-1, ::-1])
    return img


__all__ = ["Episode", "EpisodeError", "flip_image", "iter_frames", "read_episode"]
