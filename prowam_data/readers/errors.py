"""The one error type of the reader layer."""

from __future__ import annotations


class ReaderError(Exception):
    """A log cannot be detected, opened, listed or decoded.

    Messages are one line that names the file and the problem.
    """


def brief(err: BaseException, limit: int = 300) -> str:
    """Third-party error text squeezed onto one line, for embedding in a ReaderError."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
