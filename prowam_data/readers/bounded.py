"""Guards against corrupt length fields: never read past the end of a file.

The ROS1 bag and MCAP parsers read ``length`` bytes as soon as a length field says so, and
CPython's ``BufferedReader.read(n)`` allocates ``n`` bytes before reading; a flipped bit in
a length field would allocate gigabytes. ``BoundedFile`` clamps every read and seek to the
file's size, so a bad length reads short and the parser reports a truncated record.

Compressed data gets the same treatment: rosbag2 storage files in zstd file mode are
decompressed in blocks, checked against a limit and the free space before and while
they are written (:func:`decompress_zstd_file`).
"""

from __future__ import annotations

import os
import shutil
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


# --- decompression with a bound ----------------------------------------------------------
# rosbag2's zstd file mode stores each storage file compressed; reading it means writing it
# out decompressed first, and a small crafted file can decompress to any size. Every such
# write (and HDF5's declared dataset sizes) is checked against this limit and the free space.
DEFAULT_MAX_DECOMPRESSED_BYTES = 64 << 30  # 64 GiB
FREE_SPACE_MARGIN_BYTES = 256 << 20  # left free on the temporary file system
MAX_DECOMPRESSED_ENV = "PROWAM_MAX_DECOMPRESSED_BYTES"
_BLOCK_BYTES = 1 << 20


class DecompressionLimitError(ValueError):
    """Decompressed data that would pass the limit or the free space (message: one line)."""


def max_decompressed_bytes() -> int:
    """The limit: ``$PROWAM_MAX_DECOMPRESSED_BYTES`` when set (bytes), else 64 GiB."""
    raw = os.environ.get(MAX_DECOMPRESSED_ENV, "")
    try:
        return int(raw) if raw.strip() else DEFAULT_MAX_DECOMPRESSED_BYTES
    except ValueError:
        raise DecompressionLimitError(f"${MAX_DECOMPRESSED_ENV} = {raw!r} is not a number of bytes") from None


def _zstd() -> Any:
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        from backports import zstd
    return zstd


def zstd_declared_size(head: bytes) -> int | None:
    """The content size the first zstd frame header declares; None when it declares none."""
    zstd = _zstd()
    try:
        return zstd.get_frame_info(head).decompressed_size
    except zstd.ZstdError:
        return None


def decompress_zstd_file(src: Path, dst: Path, limit: int, already: int = 0) -> int:
    """Stream-decompress the zstd file ``src`` into ``dst``; returns the bytes written.

    ``already``: bytes other files of the same bag have taken of ``limit``. Raises
    DecompressionLimitError before writing when the frame header declares too much, and
    while writing once the output passes ``limit`` or the free space of ``dst``'s file system
    (less a margin); zstd.ZstdError / EOFError on corrupt data. ``dst`` may be partly written then.
    """
    zstd = _zstd()
    free = shutil.disk_usage(dst.parent).free - FREE_SPACE_MARGIN_BYTES
    bound = min(limit - already, free)
    what = "the decompression limit" if limit - already <= free else "the free space"
    with src.open("rb") as fin:
        head = fin.read(18)  # a frame header is at most 18 bytes
        declared = zstd_declared_size(head)
        if declared is not None and declared > bound:
            raise DecompressionLimitError(
                f"{src.name} declares {declared} bytes decompressed, more than {what} allows ({bound} bytes)"
            )
        fin.seek(0)
        written = 0
        dec = zstd.ZstdDecompressor()
        with dst.open("wb") as fout:
            while True:
                if dec.eof:  # concatenated frames: start the next one on what is left
                    rest = dec.unused_data
                    dec = zstd.ZstdDecompressor()
                    data = rest + fin.read(_BLOCK_BYTES)
                    if not data:
                        break
                elif dec.needs_input:
                    data = fin.read(_BLOCK_BYTES)
                    if not data:
                        raise EOFError(f"{src.name}: compressed data ends inside a zstd frame")
                else:
                    data = b""
                out = dec.decompress(data, max_length=_BLOCK_BYTES)
                written += len(out)
                if written > bound:
                    raise DecompressionLimitError(
                        f"{src.name} decompresses to more than {what} allows ({bound} bytes); stopped there"
                    )
                fout.write(out)
    return written


def decompress_zstd_bytes(data: bytes, limit: int, what: str) -> bytes:
    """One zstd-compressed message, refused once it passes ``limit`` bytes."""
    zstd = _zstd()
    declared = zstd_declared_size(data[:18])
    if declared is not None and declared > limit:
        raise DecompressionLimitError(f"{what} declares {declared} bytes decompressed (limit {limit})")
    dec = zstd.ZstdDecompressor()
    out = dec.decompress(data, max_length=limit + 1)
    if len(out) > limit:
        raise DecompressionLimitError(f"{what} decompresses to more than {limit} bytes")
    if not dec.eof:
        raise EOFError(f"{what}: compressed data ends inside a zstd frame")
    return out
