"""Resampling every stream onto one uniform frame grid at the dataset fps.

Stamps stay integer nanoseconds until here. The grid starts at the latest first
sample of all streams and keeps every frame up to the earliest last sample, at
``t_k = t_0 + k * 1e9 // fps`` (LeRobot then writes ``timestamp = k / fps``).
Numeric streams are held (last sample at or before ``t_k``) or linearly
interpolated; images take the nearest sample. A frame where any stream is older
than its ``max_staleness`` is dropped and counted, never filled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NS_PER_S = 1_000_000_000


class SyncError(ValueError):
    """Streams that cannot be put on a grid (empty, non-monotonic, NaN, no overlap)."""


@dataclass
class Stream:
    """One mapped stream: stamps (chosen source) and, for numeric streams, values."""

    key: str  # feature key
    topic: str
    t_ns: np.ndarray  # int64 (N,)
    values: np.ndarray | None  # float64 (N, D); None for images
    interpolation: str  # hold | linear | nearest
    max_staleness_ns: int

    def check(self) -> None:
        """Raise SyncError for an empty stream, stamps going back in time, or NaN/inf."""
        if len(self.t_ns) == 0:
            raise SyncError(f"no messages on {self.topic} (feature {self.key})")
        back = np.flatnonzero(np.diff(self.t_ns) < 0)
        if len(back):
            i = int(back[0]) + 1
            dt_ms = (int(self.t_ns[i - 1]) - int(self.t_ns[i])) / 1e6
            raise SyncError(
                f"non-monotonic stamps on {self.topic}: message {i} is {dt_ms:.3f} ms earlier than message {i - 1}"
            )
        if self.values is not None:
            bad = np.flatnonzero(~np.isfinite(self.values).all(axis=1))
            if len(bad):
                raise SyncError(
                    f"NaN or inf in {self.topic} (feature {self.key}) at message {int(bad[0])} "
                    f"({len(bad)} message{'s' if len(bad) > 1 else ''} in all)"
                )


@dataclass
class Resampled:
    """A stream on the grid: values (numeric) or source indices (images)."""

    key: str
    values: np.ndarray | None  # float64 (K, D) on kept frames
    index: np.ndarray  # int64 (K,): source sample used (nearest / latest at or before)
    staleness_ns: np.ndarray  # int64 (K,)


@dataclass
class SyncReport:
    """Per-episode synchronisation statistics, written into the dataset metadata."""

    fps: int
    t_start_ns: int
    t_end_ns: int
    grid_frames: int
    kept_frames: int
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> frames
    worst_staleness_s: dict[str, float] = field(default_factory=dict)  # feature -> over kept frames
    mean_staleness_s: dict[str, float] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)  # feature -> source messages

    @property
    def duration_s(self) -> float:
        return (self.t_end_ns - self.t_start_ns) / NS_PER_S

    def to_json(self) -> dict[str, object]:
        return {
            "fps": self.fps,
            "t_start_ns": self.t_start_ns,
            "t_end_ns": self.t_end_ns,
            "duration_s": self.duration_s,
            "grid_frames": self.grid_frames,
            "kept_frames": self.kept_frames,
            "dropped_frames": sum(self.dropped.values()),
            "dropped": dict(sorted(self.dropped.items())),
            "worst_staleness_s": dict(sorted(self.worst_staleness_s.items())),
            "mean_staleness_s": dict(sorted(self.mean_staleness_s.items())),
            "samples": dict(sorted(self.samples.items())),
        }


def make_grid(streams: list[Stream], fps: int) -> np.ndarray:
    """Uniform grid (int64 ns) over the span that every stream covers."""
    t0 = max(int(s.t_ns[0]) for s in streams)
    t1 = min(int(s.t_ns[-1]) for s in streams)
    if t1 < t0:
        late = max(streams, key=lambda s: int(s.t_ns[0]))
        early = min(streams, key=lambda s: int(s.t_ns[-1]))
        raise SyncError(
            f"streams do not overlap in time: {early.topic} ends {(t0 - t1) / 1e9:.3f} s before {late.topic} starts"
        )
    n = (t1 - t0) * fps // NS_PER_S + 1
    return t0 + (np.arange(n, dtype=np.int64) * NS_PER_S) // fps


def _resample_one(s: Stream, grid: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    t = s.t_ns
    prev = np.searchsorted(t, grid, side="right") - 1  # latest sample at or before t_k
    prev = np.clip(prev, 0, len(t) - 1)
    nxt = np.clip(prev + 1, 0, len(t) - 1)
    age_prev = grid - t[prev]  # >= 0 inside the grid span
    age_next = t[nxt] - grid
    if s.interpolation == "nearest" or s.values is None:
        use_next = (age_next >= 0) & (age_next < age_prev)
        index = np.where(use_next, nxt, prev)
        stale = np.abs(grid - t[index])
        return (None if s.values is None else s.values[index]), index, stale
    if s.interpolation == "hold":
        return s.values[prev], prev, age_prev
    # linear: both bracketing samples must be fresh, unless t_k falls on a sample
    span = (t[nxt] - t[prev]).astype(np.float64)
    w = np.divide(age_prev, span, out=np.zeros_like(span), where=span > 0)[:, None]  # (K, 1)
    values = s.values[prev] * (1.0 - w) + s.values[nxt] * w
    stale = np.where((nxt > prev) & (age_prev > 0), np.maximum(age_prev, age_next), age_prev)
    return values, prev, stale


def resample(streams: list[Stream], fps: int) -> tuple[np.ndarray, list[Resampled], SyncReport]:
    """Put every stream on one grid; returns kept grid times, resampled streams, report."""
    for s in streams:
        s.check()
    grid = make_grid(streams, fps)
    raw = [_resample_one(s, grid) for s in streams]
    keep = np.ones(len(grid), dtype=bool)
    dropped: dict[str, int] = {}
    for s, (_, _, stale) in zip(streams, raw, strict=True):
        bad = stale > s.max_staleness_ns
        newly = int((bad & keep).sum())
        if newly:
            reason = f"stale {s.key} ({s.topic}, > {s.max_staleness_ns / 1e9:g} s)"
            dropped[reason] = dropped.get(reason, 0) + newly
        keep &= ~bad
    out: list[Resampled] = []
    worst: dict[str, float] = {}
    mean: dict[str, float] = {}
    for s, (values, index, stale) in zip(streams, raw, strict=True):
        kept_stale = stale[keep]
        out.append(Resampled(s.key, None if values is None else values[keep], index[keep], kept_stale))
        worst[s.key] = float(kept_stale.max()) / 1e9 if len(kept_stale) else 0.0
        mean[s.key] = float(kept_stale.mean()) / 1e9 if len(kept_stale) else 0.0
    report = SyncReport(
        fps=fps,
        t_start_ns=int(grid[0]),
        t_end_ns=int(grid[-1]),
        grid_frames=len(grid),
        kept_frames=int(keep.sum()),
        dropped=dropped,
        worst_staleness_s=worst,
        mean_staleness_s=mean,
        samples={s.key: len(s.t_ns) for s in streams},
    )
    return grid[keep], out, report
