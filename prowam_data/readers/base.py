"""The reader interface shared by every log format, and ``open_log``."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from prowam_data.readers.convert import SUPPORTED_TYPES, is_supported, normalize_type, to_record
from prowam_data.readers.errors import ReaderError, brief
from prowam_data.readers.records import Record, TopicInfo

# One raw message: topic, stored type name, receive time (ns), and a thunk that decodes it.
RawMessage = tuple[str, str, int, Callable[[], Any]]


class LogReader(ABC):
    """An open log: topic listing, metadata and records in receive-time order.

    ``format`` is "ros1", "ros2-sqlite3", "ros2-mcap", "mcap", "hdf5-act" or "hdf5-robomimic".
    """

    path: Path
    format: str

    @abstractmethod
    def _catalog(self) -> dict[str, str]:
        """Every topic of the log and its stored type name."""

    @abstractmethod
    def _stats(self) -> dict[str, tuple[int, int | None, int | None]]:
        """Per topic: message count (as the log's own index says) and first/last t_ns."""

    @abstractmethod
    def _stream(self, topics: set[str]) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` in receive-time order; checks (e.g. types) run eagerly."""

    @abstractmethod
    def metadata(self) -> dict[str, str]:
        """Free-form key/value metadata stored in the log."""

    @abstractmethod
    def close(self) -> None: ...

    def _decodable(self, topic: str) -> bool:
        """Whether the topic's serialization can be decoded (beyond its type being supported)."""
        return True

    def topics(self) -> list[TopicInfo]:
        """All topics, unsupported types included, sorted by name."""
        stats = self._stats()
        return [
            TopicInfo(
                name,
                normalize_type(msgtype),
                *stats.get(name, (0, None, None)),
                is_supported(msgtype) and self._decodable(name),
            )
            for name, msgtype in sorted(self._catalog().items())
        ]

    def messages(self, topics: Collection[str], stamps_only: Collection[str] = ()) -> Iterator[Record]:
        """Records of ``topics`` in receive-time order (ties keep log order).

        ``stamps_only``: image topics whose records may come without their bytes (only the
        stamps are wanted); readers that cannot skip them cheaply give them whole.
        Raises ReaderError at once if a topic is missing or of an unsupported type.
        """
        catalog = self._catalog()
        wanted = set(topics)
        if missing := sorted(wanted - catalog.keys()):
            raise ReaderError(
                f"{self.path}: topic(s) not in log: {', '.join(missing)} "
                f"(log has: {', '.join(sorted(catalog)) or 'no topics'})"
            )
        if bad := [t for t in sorted(wanted) if not is_supported(catalog[t])]:
            raise ReaderError(
                f"{self.path}: unsupported message type "
                f"{', '.join(f'{catalog[t]} on {t}' for t in bad)} "
                f"(supported: {', '.join(SUPPORTED_TYPES)})"
            )
        if bad := [t for t in sorted(wanted) if not self._decodable(t)]:
            raise ReaderError(f"{self.path}: no decoder for the serialization of {', '.join(bad)}")
        if not wanted:  # (the rosbags readers treat no connections as all of them)
            return iter(())
        return self._records(self._stream(wanted))

    def _records(self, stream: Iterator[RawMessage]) -> Iterator[Record]:
        seen: Counter[str] = Counter()
        for topic, msgtype, t_ns, decode in stream:
            index = seen[topic]
            seen[topic] += 1
            try:
                msg = decode()
            except Exception as err:  # decoders raise arbitrary types on corrupt bytes
                raise ReaderError(
                    f"{self.path}: cannot decode message #{index} on {topic} ({msgtype}): "
                    f"{type(err).__name__}: {brief(err)}"
                ) from err
            try:
                record = to_record(msgtype, msg, topic, t_ns)
            except ReaderError as err:
                raise ReaderError(f"{self.path}: {err}") from err
            yield record

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
