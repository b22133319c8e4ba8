"""Run fuzz cases in process: build, read everything, classify the outcome.

Every case must end in records or a ``ReaderError`` whose message is one line naming the
log. Anything else (another exception type, an alarm after ``CASE_TIMEOUT_S``, a
``MemoryError`` under the address-space limit) is a failure.
"""

from __future__ import annotations

import resource
import shutil
import signal
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from mutators import Case, SeedLog, boundaries, build_case, mutators_for

from prowam_data.readers import ImageDecodeError, ImageRecord, LogReader, ReaderError, decode_image, open_log

CASE_TIMEOUT_S = 10
MEMORY_HEADROOM = 1 << 30  # address space a case may add to the process (RLIMIT_AS)
SYNTH_FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")


class CaseTimeout(BaseException):  # BaseException: readers must not swallow it
    pass


@dataclass
class Outcome:
    case: Case
    detail: str
    result: str  # "records", "reader_error" or the failing exception type's name
    message: str = ""
    records: int = 0

    @property
    def failed(self) -> bool:
        return self.result not in ("records", "reader_error")


def _vm_size() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@contextmanager
def guarded(timeout_s: int = CASE_TIMEOUT_S, headroom: int = MEMORY_HEADROOM) -> Iterator[None]:
    """An alarm and an address-space limit (current size + headroom) around one case."""

    def on_alarm(signum: int, frame: object) -> None:
        raise CaseTimeout(f"case ran over {timeout_s} s")

    old_handler = signal.signal(signal.SIGALRM, on_alarm)
    old_limit = resource.getrlimit(resource.RLIMIT_AS)
    limit = _vm_size() + headroom
    if old_limit[1] != resource.RLIM_INFINITY:
        limit = min(limit, old_limit[1])
    resource.setrlimit(resource.RLIMIT_AS, (limit, old_limit[1]))
    signal.alarm(timeout_s)
    try:
        yield
    finally:
        signal.alarm(0)
        resource.setrlimit(resource.RLIMIT_AS, old_limit)
        signal.signal(signal.SIGALRM, old_handler)


def exercise(path: Path) -> int:
    """open_log, topics, metadata, every supported topic's records, decode_image on images."""
    n = 0
    with open_log(path) as reader:
        topics = reader.topics()
        reader.metadata()
        supported = [t.name for t in topics if t.supported]
        if not supported:
            return 0
        n += read_records(reader, supported, path, check_message)
    return n


def read_records(reader: LogReader, topics: list[str], path: Path, check: Callable[[ReaderError, Path], None]) -> int:
    """Every record of ``topics``, decoding each image; ``check`` vets the message of an image that fails."""
    n = 0
    for rec in reader.messages(topics):
        n += 1
        if isinstance(rec, ImageRecord):
            try:
                decode_image(rec, str(path))
            except ImageDecodeError as err:
                check(err, path)
    return n


def check_message(err: ReaderError, path: Path) -> None:
    text = str(err)
    if "\n" in text or str(path) not in text:
        raise AssertionError(f"ReaderError message must be one line naming {path}: {text!r}")


def run_case(case: Case, seeds: dict[str, SeedLog], workdir: Path, keep: bool = False) -> Outcome:
    """Build and read one case under the guards; never raises (except KeyboardInterrupt)."""
    out = workdir / "case"
    shutil.rmtree(out, ignore_errors=True)
    detail = ""
    try:
        path, detail = build_case(case, seeds, out)
        with guarded():
            try:
                n = exercise(path)
            except ReaderError as err:
                check_message(err, path)
                return Outcome(case, detail, "reader_error", str(err))
        return Outcome(case, detail, "records", records=n)
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # noqa: BLE001 - every other exception is the finding
        tb = "".join(traceback.format_exception(err, limit=-8))
        return Outcome(case, detail, type(err).__name__, tb)
    finally:
        if not keep:
            shutil.rmtree(out, ignore_errors=True)


def plan(seeds: list[SeedLog], per_seed: int, seed: int, boundaries_per_seed: int | None = None) -> list[Case]:
    """Cases for ``seeds``: truncation at record boundaries (every one, or a spread of
    ``boundaries_per_seed``), then ``per_seed`` random mutations per seed log (mutators in
    turn), then bad-image logs in every writer format. Deterministic in ``seed``."""
    cases: list[Case] = []
    for s in seeds:
        data = (s.storage_files[0]).read_bytes()
        kind = s.storage if s.fmt == "ros2" else s.fmt
        n = len(boundaries(kind, data))
        picks = range(n) if boundaries_per_seed is None or n <= boundaries_per_seed else _spread(n, boundaries_per_seed)
        cases += [Case(s.name, "truncate_boundary", seed, i) for i in picks]
        names = [m for m in mutators_for(s) if m != "truncate_boundary"]
        cases += [Case(s.name, names[i % len(names)], seed * 1_000_003 + i) for i in range(per_seed)]
    return cases


def _spread(n: int, k: int) -> list[int]:
    return sorted({round(i * (n - 1) / max(1, k - 1)) for i in range(k)})


def image_cases(count: int, seed: int) -> list[Case]:
    return [Case(f"synth/{SYNTH_FORMATS[i % 4]}", "bad_images", seed * 1_000_003 + i) for i in range(count)]
