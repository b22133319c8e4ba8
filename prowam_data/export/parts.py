"""The episodes of a log: the whole log, the demonstrations ``[episodes]`` cuts out of it, or HDF5 demos.

Planned before any episode is written, so that each episode is its own shard (and
``--resume`` counts episodes, not logs). Whole bags are planned without being opened;
split bags read only their marker (or gap) topic; HDF5 files list their demo groups.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prowam_data.constants import OBS_STATE
from prowam_data.export.episode import EpisodeError
from prowam_data.mapping import Mapping
from prowam_data.readers import ArrayRecord, Hdf5Reader, LogReader, StringRecord, detect_format, open_log
from prowam_data.sync.split import bool_events, gap_windows, marker_windows

BOOL_TYPE = "std_msgs/msg/Bool"


@dataclass(frozen=True)
class LogPart:
    """One planned episode: a log, and which part of it."""

    source: Path  # the log file or bag directory
    name: str  # "<log>", "<log>#<k>" (k-th demonstration) or "<log>#<demo>" (an HDF5 demo group)
    demo: str = ""  # HDF5 robomimic: the demo group
    window: tuple[int, int] | None = None  # receive-time span [start, end) of one demonstration
    success: bool | None = None  # HDF5: the demo's recorded success flag, where the file has one

    def to_json(self) -> dict[str, Any]:
        return {
            "source": str(self.source),
            "name": self.name,
            "demo": self.demo,
            "window": list(self.window) if self.window else None,
            "success": self.success,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LogPart:
        window = d.get("window")
        return cls(Path(d["source"]), d["name"], d.get("demo", ""), tuple(window) if window else None, d.get("success"))


def whole(log: Path) -> LogPart:
    return LogPart(Path(log), str(log))


def open_part(part: LogPart, mapping: Mapping) -> LogReader:
    """The reader of ``part``'s log (HDF5: its demo group, at the mapping's rate)."""
    return open_log(part.source, demo=part.demo or None, rate_hz=mapping.hdf5.rate_hz or None)


def log_parts(log: Path, mapping: Mapping) -> list[LogPart]:
    """The episodes of ``log`` under ``mapping``, in order.

    Raises ReaderError (unreadable log) or EpisodeError (nothing to cut, a bad marker).
    """
    log = Path(log)
    if detect_format(log) == "hdf5":
        if mapping.episodes.split:
            raise EpisodeError(f"{log}: [episodes] split is for bags; the demo groups of an HDF5 file are its episodes")
        with Hdf5Reader(log) as reader:
            if reader.layout != "robomimic":
                return [whole(log)]
            demos = reader.demos(mapping.hdf5.mask, mapping.hdf5.success_only)
            if not demos:
                raise EpisodeError(
                    f"{log}: no demo left of {len(reader.demos())} after [hdf5] mask = {mapping.hdf5.mask!r}, "
                    f"success_only = {str(mapping.hdf5.success_only).lower()}"
                )
            return [LogPart(log, f"{log}#{d}", demo=d, success=reader.success(d)) for d in demos]
    if not mapping.episodes.split:
        return [whole(log)]
    with open_log(log) as reader:
        windows = split_windows(reader, mapping)
    if not windows:
        spec = mapping.episodes
        what = f"marker topic {spec.topic} has no {spec.start!r}" if spec.split == "topic" else "gap topic is empty"
        raise EpisodeError(f"{log}: [episodes] finds no demonstration ({what})")
    return [LogPart(log, f"{log}#{k}", window=w) for k, w in enumerate(windows)]


def split_windows(reader: LogReader, mapping: Mapping) -> list[tuple[int, int]]:
    """The demonstrations of one log, as receive-time windows."""
    spec = mapping.episodes
    if spec.split == "gap":
        topic = spec.topic or _state_topic(mapping)
        stamps = np.asarray([rec.t_ns for rec in reader.messages([topic])], dtype=np.int64)
        return gap_windows(np.sort(stamps), int(round(spec.min_gap_s * 1e9)))
    types = {t.name: t.msgtype for t in reader.topics()}
    is_bool = types.get(spec.topic) == BOOL_TYPE
    texts: list[tuple[int, str]] = []
    flags: list[tuple[int, bool]] = []
    for rec in reader.messages([spec.topic]):
        if isinstance(rec, StringRecord):
            texts.append((rec.t_ns, rec.text.strip()))
        elif is_bool and isinstance(rec, ArrayRecord):
            flags.append((rec.t_ns, bool(rec.values[0])))
        else:
            raise EpisodeError(
                f"[episodes] marker topic {spec.topic} is {types.get(spec.topic)}; expected std_msgs/String or Bool"
            )
    events = bool_events(flags, spec.start, spec.stop) if is_bool else texts
    return marker_windows(events, spec.start, spec.stop)


def _state_topic(mapping: Mapping) -> str:
    state = mapping.feature(OBS_STATE)
    if state is None:  # (the mapping's validation asks for one)
        raise EpisodeError('[episodes] split = "gap" needs topic = "..."')
    return state.parts[0].stream


__all__ = ["LogPart", "log_parts", "open_part", "split_windows", "whole"]
