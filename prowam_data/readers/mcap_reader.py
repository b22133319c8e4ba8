"""Standalone MCAP files (ros2msg/CDR, ros1msg/ROS1 or JSON channels) via the mcap library."""

from __future__ import annotations

import json
import logging
import struct
from collections import Counter
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from zstandard import ZstdError, frame_content_size

from prowam_data.readers.base import LogReader, RawMessage
from prowam_data.readers.bounded import BoundedFile
from prowam_data.readers.detect import MCAP_MAGIC
from prowam_data.readers.errors import ReaderError, brief

log = logging.getLogger(__name__)

# What the mcap library and its decompressors raise on truncated or corrupt bytes.
# KeyError: a chunk's message names a channel the summary lacks.
_CORRUPT = (McapError, struct.error, EOFError, OSError, ValueError, RuntimeError, OverflowError, KeyError, ZstdError)
# The mcap library allocates a zstd chunk's declared uncompressed size before decompressing
# it (when the frame does not say its size); larger than this, a chunk is taken as corrupt.
_MAX_CHUNK_RATIO = 256  # uncompressed bytes per compressed byte ...
_MAX_CHUNK_FLOOR = 256 << 20  # ... above this size
_DECODABLE = {
    (MessageEncoding.CDR, SchemaEncoding.ROS2),
    (MessageEncoding.ROS1, SchemaEncoding.ROS1),
}


class JsonDecoderFactory(DecoderFactory):
    """Decodes JSON-encoded channels (any schema) into dicts."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == MessageEncoding.JSON else None


class _Scan:
    """One pass over every record of the file: channels, schemas, counts and times."""

    def __init__(self, stream: BoundedFile, check_chunk: Callable[[str, int, bytes, int, int], None]) -> None:
        stream.seek(0)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: Counter[int] = Counter()
        self.times: dict[int, tuple[int, int]] = {}
        for record in self._records(stream, check_chunk):
            if isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Message):
                cid, t = record.channel_id, record.log_time
                self.counts[cid] += 1
                first, last = self.times.get(cid, (t, t))
                self.times[cid] = (min(first, t), max(last, t))

    @staticmethod
    def _records(stream: BoundedFile, check_chunk: Callable[[str, int, bytes, int, int], None]) -> Iterator[Any]:
        for record in StreamReader(stream, validate_crcs=True, emit_chunks=True, record_size_limit=stream.size).records:
            if isinstance(record, Chunk):
                check_chunk(record.compression, record.uncompressed_size, record.data, len(record.data), -1)
                yield from breakup_chunk(record, validate_crc=True)
            else:
                yield record


class McapLogReader(LogReader):
    """A standalone .mcap file; uses its summary section when it has a complete one."""

    format = "mcap"

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        try:
            # BoundedFile: reads stop at the end of the file whatever a length field says
            self._file = BoundedFile(self.path.open("rb"))
        except OSError as err:
            raise ReaderError(f"{self.path}: cannot open ({err.strerror})") from err
        self._factories = [Ros2DecoderFactory(), Ros1DecoderFactory(), JsonDecoderFactory()]
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._scan: _Scan | None = None
        try:
            self._reader = SeekingReader(self._file, validate_crcs=True, record_size_limit=self._file.size)
            summary = self._summary()
            if summary is None:
                log.info("%s: no usable summary section, scanning the whole file", self.path)
                self._scan = self._scanned()
                self._schemas, self._channels = self._scan.schemas, self._scan.channels
                self._counts: Counter[int] = self._scan.counts
            else:
                assert summary.statistics is not None
                self._check_chunks(summary)
                self._schemas, self._channels = summary.schemas, summary.channels
                self._counts = Counter(summary.statistics.channel_message_counts)
        except BaseException as err:
            self._file.close()
            if isinstance(err, _CORRUPT):
                raise self._corrupt(err) from err
            raise

    def _corrupt(self, err: BaseException) -> ReaderError:
        return ReaderError(f"{self.path}: truncated or corrupt MCAP file (mcap: {brief(err)})")

    def _check_chunk(self, compression: str, declared: int, head: bytes, compressed: int, offset: int) -> None:
        """Refuse a zstd chunk whose uncompressed size (the frame's, else the declared one) is implausible."""
        if compression != "zstd":
            return  # lz4 frames checksum their size; uncompressed chunks were read within the file
        framed = frame_content_size(head)
        where = f"chunk at byte {offset}" if offset >= 0 else "a chunk"
        if framed >= 0 and framed != declared:
            raise ReaderError(f"{self.path}: corrupt MCAP file ({where} declares {declared} bytes, its data {framed})")
        if max(framed, declared) > max(_MAX_CHUNK_FLOOR, _MAX_CHUNK_RATIO * compressed):
            raise ReaderError(
                f"{self.path}: corrupt MCAP file ({where} declares {declared} uncompressed bytes "
                f"from {compressed} compressed)"
            )

    def _check_chunks(self, summary: Summary) -> None:
        """The chunk records the summary points at, read up to the start of their data."""
        for index in summary.chunk_indexes:
            self._file.seek(index.chunk_start_offset)
            head = self._file.read(9 + 32)
            opcode, _, _, _, declared, _, comp_len = struct.unpack("<BQQQQII", head)
            compression = self._file.read(comp_len)
            (compressed,) = struct.unpack("<Q", self._file.read(8))
            self._check_chunk(compression.decode(), declared, self._file.read(18), compressed, index.chunk_start_offset)

    def _summary(self) -> Summary | None:
        """The summary section, if the file ends properly and it lists every channel."""
        self._file.seek(0, 2)
        if self._file.tell() < 2 * len(MCAP_MAGIC):
            return None
        self._file.seek(-len(MCAP_MAGIC), 2)
        if self._file.read() != MCAP_MAGIC:
            return None
        try:
            summary = self._reader.get_summary()
        except _CORRUPT as err:
            log.info("%s: unreadable summary (%s)", self.path, brief(err))
            return None
        stats = summary.statistics if summary else None
        if summary is None or stats is None or len(summary.channels) != stats.channel_count:
            return None
        return summary

    def _scanned(self) -> _Scan:
        try:
            return _Scan(self._file, self._check_chunk)
        except _CORRUPT as err:
            raise self._corrupt(err) from err

    def _topic_channels(self, topic: str) -> list[Channel]:
        return [c for c in self._channels.values() if c.topic == topic]

    def _catalog(self) -> dict[str, str]:
        catalog: dict[str, str] = {}
        for channel in self._channels.values():
            schema = self._schemas.get(channel.schema_id)
            catalog.setdefault(channel.topic, schema.name if schema else "")
        return catalog

    def _decodable(self, topic: str) -> bool:
        def ok(channel: Channel) -> bool:
            schema = self._schemas.get(channel.schema_id)
            return channel.message_encoding == MessageEncoding.JSON or (
                schema is not None and (channel.message_encoding, schema.encoding) in _DECODABLE
            )

        return all(ok(c) for c in self._topic_channels(topic))

    def _stats(self) -> dict[str, tuple[int, int | None, int | None]]:
        if self._scan is None:
            self._scan = self._scanned()
        stats: dict[str, tuple[int, int | None, int | None]] = {}
        for topic in self._catalog():
            cids = [c.id for c in self._topic_channels(topic)]
            spans = [self._scan.times[c] for c in cids if c in self._scan.times]
            stats[topic] = (
                sum(self._counts[c] for c in cids),
                min((s[0] for s in spans), default=None),
                max((s[1] for s in spans), default=None),
            )
        return stats

    def _decode(self, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            decoder = next(
                d for f in self._factories if (d := f.decoder_for(channel.message_encoding, schema)) is not None
            )
            self._decoders[channel.id] = decoder
        return decoder(data)

    def _stream(self, topics: set[str]) -> Iterator[RawMessage]:
        try:
            for schema, channel, message in self._reader.iter_messages(topics=topics):
                yield (
                    channel.topic,
                    schema.name if schema else "",
                    message.log_time,
                    partial(self._decode, schema, channel, message.data),
                )
        except _CORRUPT as err:
            raise self._corrupt(err) from err

    def metadata(self) -> dict[str, str]:
        try:
            return {
                f"{record.name}.{key}": value
                for record in self._reader.iter_metadata()
                for key, value in record.metadata.items()
            }
        except _CORRUPT as err:
            raise self._corrupt(err) from err

    def close(self) -> None:
        self._file.close()
