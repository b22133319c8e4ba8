"""Guards against corrupt length fields: never read past the end of a file.

The ROS1 bag and MCAP parsers read ``length`` bytes as soon as a length field says so, and
CPython's ``BufferedReader.read(n)`` allocates ``n`` bytes before reading; a flipped bit in
a length field would allocate gigabytes. ``BoundedFile`` clamps every read and seek to the
file's size, so a bad length reads short and the parser reports a truncated record.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Any


class BoundedFile:
    """A read-only binary file whose reads and seeks stay within its size."""

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self.size = os.fstat(raw.fileno()).st_size

    def read(self, n: int | None = -1) -> bytes:
        if n is None or n < 0:
            return self._raw.read()
        return self._raw.read(min(n, max(0, self.size - self._raw.tell())))

    def readline(self, limit: int | None = -1) -> bytes:
        return self._raw.readline(-1 if limit is None else limit)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self._raw.tell(), os.SEEK_END: self.size}[whence]
        return self._raw.seek(max(0, min(base + offset, self.size)))

    def tell(self) -> int:
        return self._raw.tell()

    def close(self) -> None:
        self._raw.close()

    @property
    def closed(self) -> bool:
        return self._raw.closed

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def __enter__(self) -> BoundedFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._raw, name)


class BoundedPath(type(Path())):  # type: ignore[misc]
    """A path whose binary ``open`` returns a ``BoundedFile`` (for readers that open paths themselves)."""

    def open(self, mode: str = "r", *args: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        f = super().open(mode, *args, **kwargs)
        return BoundedFile(f) if mode == "rb" else f
