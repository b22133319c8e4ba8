"""Crash-safe file-system steps shared by every writer: one-writer locks, directory swaps, atomic JSON."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


class LockedError(RuntimeError):
    """Another prowam process holds the lock of this output."""


def lock_path_for(target: Path) -> Path:
    return target.parent / f".{target.name}.lock"


@contextlib.contextmanager
def exclusive_lock(target: Path) -> Iterator[None]:
    """Refuse a second prowam process writing ``target`` (``flock``: released by the kernel on kill)."""
    path = lock_path_for(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = path.open("a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            fh.seek(0)
            holder = fh.read().strip() or "?"
            raise LockedError(f"{target}: another prowam process (pid {holder}) is writing this output") from err
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        try:
            yield
        finally:  # removed while still held, so no other process can take the old file's lock
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
    finally:
        fh.close()


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with renameat2(RENAME_EXCHANGE); False where unsupported."""
    libc_name = ctypes.util.find_library("c")
    if not libc_name:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def replace_dir(new: Path, target: Path, aside: Path) -> None:
    """Put directory ``new`` at ``target``; an old ``target`` is removed afterwards.

    Where the kernel can swap two paths atomically (Linux renameat2), a reader sees
    either the old or the new directory, never neither. Elsewhere the old one is moved
    to ``aside`` first, so a crash between the two renames leaves it there intact.
    """
    if not target.exists():
        os.replace(new, target)
        return
    if _exchange(new, target):
        shutil.rmtree(new)  # now holds the old directory
        return
    shutil.rmtree(aside, ignore_errors=True)
    os.replace(target, aside)
    os.replace(new, target)
    shutil.rmtree(aside)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to a temporary file next to ``path``, then rename it into place."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
