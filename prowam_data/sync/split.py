"""Several demonstrations in one log: the receive-time windows ``[start, end)`` that cut it.

Two ways to find them, both on integer-nanosecond receive times:

- a marker topic (:func:`marker_windows`): a text (or a Bool rising edge) starts a
  demonstration, another text (a falling edge) ends it. A start while one is open ends
  the open one there; a stop with none open is ignored; one still open at the end of the
  log runs to the end.
- a gap (:func:`gap_windows`): a pause of at least ``min_gap_ns`` between two messages of a
  topic ends one demonstration and the next message starts the following one.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

logger = logging.getLogger(__name__)

END_OF_LOG_NS = 2**63 - 1


def bool_events(values: Iterable[tuple[int, bool]], start: str, stop: str) -> list[tuple[int, str]]:
    """Bool markers as start / stop events: a rising edge (or a first True) starts, a falling edge stops."""
    events: list[tuple[int, str]] = []
    last = False
    for t_ns, value in values:
        if value and not last:
            events.append((t_ns, start))
        elif last and not value:
            events.append((t_ns, stop))
        last = bool(value)
    return events


def marker_windows(events: Iterable[tuple[int, str]], start: str, stop: str) -> list[tuple[int, int]]:
    """Windows from (t_ns, text) marker events, in order; texts other than ``start``/``stop`` are ignored."""
    windows: list[tuple[int, int]] = []
    open_ns: int | None = None
    ignored = 0
    for t_ns, text in events:
        if text == start:
            if open_ns is not None:
                windows.append((open_ns, t_ns))
            open_ns = t_ns
        elif text == stop and open_ns is not None:
            windows.append((open_ns, t_ns))
            open_ns = None
        else:
            ignored += 1
    if open_ns is not None:
        windows.append((open_ns, END_OF_LOG_NS))
    if ignored:
        logger.debug("%d marker messages were neither an awaited start nor stop", ignored)
    return [w for w in windows if w[1] > w[0]]


def gap_windows(t_ns: np.ndarray, min_gap_ns: int) -> list[tuple[int, int]]:
    """Windows over the runs of ``t_ns`` (sorted) with no pause of ``min_gap_ns`` or more."""
    if len(t_ns) == 0:
        return []
    t = np.asarray(t_ns, dtype=np.int64)
    cuts = np.flatnonzero(np.diff(t) >= min_gap_ns) + 1  # first message of each later run
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(t)]])
    return [(int(t[a]), int(t[b - 1]) + 1) for a, b in zip(starts, ends, strict=True)]


__all__ = ["END_OF_LOG_NS", "bool_events", "gap_windows", "marker_windows"]
