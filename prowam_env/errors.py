"""The environment layer's one error type."""

from __future__ import annotations


class EnvError(ValueError):
    """A malformed action, reset option, config value or policy output (a ``ValueError``)."""
