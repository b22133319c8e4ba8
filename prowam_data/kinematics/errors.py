"""The kinematics layer's one error type, and the name lists its messages show."""

from __future__ import annotations

from collections.abc import Sequence


class KinematicsError(ValueError):
    """The one error type of the kinematics layer (bad robot name, URDF or MJCF, frame, joints or input)."""


def preview(names: Sequence[str], limit: int = 12) -> str:
    """A one-line, truncated list of names for error messages."""
    shown = ", ".join(repr(n) for n in names[:limit])
    return f"[{shown}, ... ({len(names) - limit} more)]" if len(names) > limit else f"[{shown}]"


def first_line(err: BaseException) -> str:
    """The first line of a parser's message (or the exception's type), for a one-line error."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__
