"""ROS1 bags and rosbag2 directories (sqlite3 or mcap storage, possibly split) via rosbags.

rosbags' low-level readers are used rather than ``rosbags.highlevel.AnyReader``:
AnyReader parses every embedded message definition on open, so a single definition it
cannot parse (e.g. a service event type) makes the whole bag unreadable; it tells ROS1
from ROS2 by the ``.bag`` suffix; and rosbag2's directory reader pairs storage and
metadata.yaml connections by QoS too, which silently drops every message of bags whose
metadata.yaml spells QoS differently from the storage file. Here types are parsed only
for the topics read, ROS1/ROS2 is decided by content, and each storage file is read on
its own and merged in time order.

Bags in zstd file mode are decompressed here, not by rosbags (which writes each storage
file out in full, however large): into a temporary bag directory, in blocks, against the
decompression limit and the free space (:func:`prowam_data.readers.bounded.decompress_zstd_file`),
and the directory is removed on close and on every failure. Message-mode bags get the same
limit per message.
"""

from __future__ import annotations

import heapq
import shutil
import struct
import tempfile
import weakref
from collections import defaultdict
from collections.abc import Iterator
from functools import partial
from pathlib import Path, PurePath

import apsw
from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.interfaces.typing import Typesdict
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.typesys import (
    Stores,
    TypesysError,
    get_types_from_idl,
    get_types_from_msg,
    get_typestore,
)
from rosbags.typesys.store import Typestore
from ruamel.yaml import YAML

try:
    from compression import zstd  # Python >= 3.14
except ImportError:
    from backports import zstd

from prowam_data.readers.base import LogReader, RawMessage
from prowam_data.readers.bounded import (
    BoundedPath,
    DecompressionLimitError,
    decompress_zstd_bytes,
    decompress_zstd_file,
    max_decompressed_bytes,
)
from prowam_data.readers.errors import ReaderError, brief

# Used for rosbag2 topics whose storage carries no message definition (Humble and older).
DEFAULT_ROS2_STORE = Stores.ROS2_HUMBLE
_IDL_SEP = "=" * 80 + "\n"

# What rosbags' ROS1 reader lets escape on a truncated or corrupt bag besides its ReaderError:
# struct.error / AssertionError / IndexError from its index parsing, KeyError for index entries
# that name unknown chunks or connections, UnicodeDecodeError (a ValueError) for header strings,
# ValueError for an unknown record op, OverflowError / OSError for seeks, and the errors of the
# bz2 (OSError, EOFError, ValueError) and lz4 (RuntimeError) decompressors.
_ROS1_CORRUPT = (
    Reader1Error,
    struct.error,
    AssertionError,
    IndexError,
    KeyError,
    ValueError,
    OverflowError,
    OSError,
    EOFError,
    RuntimeError,
)
# ... and its rosbag2 reader: apsw.Error from damaged sqlite files, KeyError / TypeError /
# ValueError / AttributeError for rows and metadata of the wrong type or shape, the zstd errors
# of message-compressed bags, and the errors of its MCAP storage parser on truncated files.
_ROS2_CORRUPT = (
    Reader2Error,
    apsw.Error,
    struct.error,
    AssertionError,
    IndexError,
    KeyError,
    TypeError,
    ValueError,
    AttributeError,
    OverflowError,
    OSError,
    EOFError,
    zstd.ZstdError,
)


def _embedded_types(conn: Connection) -> Typesdict:
    """Parse the message definition stored with a connection (ROS1 msg, ROS2 msg or IDL)."""
    data = conn.msgdef.data
    if conn.msgdef.format == MessageDefinitionFormat.MSG:
        return get_types_from_msg(data, conn.msgtype)
    types: Typesdict = {}
    if data.startswith(f"{_IDL_SEP}IDL: "):  # several IDL files, each after a header line
        parts = [p.split("\n", 1)[1] for p in data.split(_IDL_SEP)[1:]]
    else:
        parts = [data]
    for idl in parts:
        types.update(get_types_from_idl(idl))
    return types


class RosbagsReader(LogReader):
    """A ROS1 bag file or a rosbag2 directory."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._ros1 = self.path.is_file()
        self._listing: dict[str, tuple[str, int]] = {}  # metadata.yaml only: topic -> (type, count)
        self._undecodable = ""  # why no message can be decoded (then only topics() works)
        self._unzipped = None if self._ros1 else self._unzip_storage()  # zstd file mode: decompressed copy
        try:
            # BoundedPath: reads stop at the end of the file whatever a length field says
            bag_path = BoundedPath(self._unzipped or self.path)
            self._bag: Reader1 | Reader2 | None = (Reader1 if self._ros1 else Reader2)(bag_path)
            self._bag.open()
        except Reader2Error as err:
            if "Serialization format" not in str(err) or not self._read_listing():
                self._remove_unzipped()
                raise ReaderError(f"{self.path}: bad rosbag2 bag (rosbags: {brief(err)})") from err
            self._bag = None  # a bag in a serialization rosbags cannot decode: list it, do not read it
            self._undecodable = brief(err)
        except self._corrupt_errors as err:
            self._remove_unzipped()
            kind = "truncated, unindexed or corrupt ROS1 bag" if self._ros1 else "bad rosbag2 bag"
            raise ReaderError(f"{self.path}: {kind} (rosbags: {type(err).__name__}: {brief(err)})") from err
        except BaseException:
            self._remove_unzipped()
            raise
        if self._bag is not None:
            try:
                self._check_connections()
            except BaseException:
                self._remove_unzipped()
                raise
        if self._ros1:
            self.format = "ros1"
        else:
            info = YAML(typ="safe").load((self.path / "metadata.yaml").read_text())
            self.format = f"ros2-{info['rosbag2_bagfile_information']['storage_identifier']}"
        self._times: dict[str, tuple[int, int]] | None = None
        self._closed = False

    def _unzip_storage(self) -> Path | None:
        """A bag in zstd file mode: a temporary copy with its storage files decompressed (bounded).

        None for other bags, and for bags whose metadata.yaml cannot say (rosbags reports those).
        """
        try:
            info = YAML(typ="safe").load((self.path / "metadata.yaml").read_text())
            meta = dict(info["rosbag2_bagfile_information"])
            mode = str(meta.get("compression_mode", "") or "").lower()
            fmt = str(meta.get("compression_format", "") or "").lower()
            names = [PurePath(str(p)).name for p in meta["relative_file_paths"]]
        except Exception:  # noqa: BLE001 - any broken metadata: rosbags' own open reports it
            return None
        if mode != "file" or fmt != "zstd":
            return None
        tmp = Path(tempfile.mkdtemp(prefix="prowam-zstd-"))
        self._tmp_finalizer = weakref.finalize(self, shutil.rmtree, tmp, True)
        try:
            limit, total, plain = max_decompressed_bytes(), 0, []
            for name in names:
                src = self.path / name
                if not src.is_file():
                    raise ReaderError(f"{self.path}: storage file {name} of metadata.yaml is missing")
                plain.append(Path(name).stem if name.endswith(".zstd") else f"{name}.plain")
                total += decompress_zstd_file(src, tmp / plain[-1], limit, total)
            meta["compression_mode"] = ""
            meta["compression_format"] = ""
            meta["relative_file_paths"] = plain
            if isinstance(meta.get("files"), list):
                meta["files"] = [
                    {**f, "path": plain[i]} if isinstance(f, dict) and i < len(plain) else f
                    for i, f in enumerate(meta["files"])
                ]
            with (tmp / "metadata.yaml").open("w") as fh:
                YAML(typ="safe").dump({**info, "rosbag2_bagfile_information": meta}, fh)
        except DecompressionLimitError as err:
            self._remove_unzipped(tmp)
            raise ReaderError(f"{self.path}: {err}") from err
        except (zstd.ZstdError, EOFError) as err:
            self._remove_unzipped(tmp)
            raise ReaderError(f"{self.path}: bad zstd storage file ({type(err).__name__}: {brief(err)})") from err
        except OSError as err:
            self._remove_unzipped(tmp)
            raise ReaderError(
                f"{self.path}: cannot decompress the storage files into {tmp.parent} ({err.strerror or brief(err)})"
            ) from err
        except BaseException:
            self._remove_unzipped(tmp)
            raise
        return tmp

    def _remove_unzipped(self, tmp: Path | None = None) -> None:
        finalizer = getattr(self, "_tmp_finalizer", None)
        if finalizer is not None:
            finalizer()  # removes the directory once, now
        elif tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)

    @property
    def _corrupt_errors(self) -> tuple[type[BaseException], ...]:
        return _ROS1_CORRUPT if self._ros1 else _ROS2_CORRUPT

    def _check_connections(self) -> None:
        """Topic names and types must be strings and counts integers (metadata.yaml or .db3 can say otherwise)."""
        conns = list(self._bag.connections)  # type: ignore[union-attr]
        if isinstance(self._bag, Reader2):
            conns += [c for s in self._bag.storage.storages for c in s.connections]  # type: ignore[attr-defined]
        for c in conns:
            if not (isinstance(c.topic, str) and isinstance(c.msgtype, str) and type(c.msgcount) is int):
                self._bag.close()  # type: ignore[union-attr]
                raise ReaderError(
                    f"{self.path}: bad connection metadata: topic {c.topic!r}, type {c.msgtype!r}, "
                    f"message count {c.msgcount!r}"
                )

    def _read_listing(self) -> bool:
        """Topics and counts from metadata.yaml alone; False when it cannot be read."""
        try:
            info = YAML(typ="safe").load((self.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
            for entry in info["topics_with_message_count"]:
                meta = entry["topic_metadata"]
                if not isinstance(meta["name"], str) or not isinstance(meta["type"], str):
                    return False
                self._listing[meta["name"]] = (meta["type"], int(entry["message_count"]))
        except (OSError, KeyError, TypeError, ValueError, AttributeError):
            return False
        return True

    def _decodable(self, topic: str) -> bool:
        return not self._undecodable

    def _catalog(self) -> dict[str, str]:
        if self._bag is None:
            return {t: ty for t, (ty, _) in self._listing.items()}
        return {c.topic: c.msgtype for c in self._bag.connections}

    def _stats(self) -> dict[str, tuple[int, int | None, int | None]]:
        if self._bag is None:
            return {t: (n, None, None) for t, (_, n) in self._listing.items()}
        counts: dict[str, int] = defaultdict(int)
        for conn in self._bag.connections:
            counts[conn.topic] += conn.msgcount
        times = self._first_last()
        return {t: (n, *times.get(t, (None, None))) for t, n in counts.items()}

    def _first_last(self) -> dict[str, tuple[int, int]]:
        """First/last receive time per topic: from the index for ROS1, one raw pass for ROS2."""
        if self._times is None:
            if isinstance(self._bag, Reader1):
                stamps = [
                    (c.topic, idx[0].time, idx[-1].time)
                    for c in self._bag.connections
                    if (idx := self._bag.indexes[c.id])
                ]
            else:
                stamps = [(c.topic, t, t) for c, t, _ in self._raw(set(self._catalog()))]
            times: dict[str, tuple[int, int]] = {}
            for topic, first, last in stamps:
                old = times.get(topic, (first, last))
                times[topic] = (min(old[0], first), max(old[1], last))
            self._times = times
        return self._times

    def _connections(self, topics: set[str]) -> list[Connection]:
        """Connections of ``topics``; for rosbag2 those of the storage files (they carry
        the message definitions and are what the storage readers accept)."""
        if isinstance(self._bag, Reader1):
            conns = self._bag.connections
        else:
            conns = [c for s in self._bag.storage.storages for c in s.connections]  # type: ignore[attr-defined]
        return [c for c in conns if c.topic in topics]

    def _raw(self, topics: set[str]) -> Iterator[tuple[Connection, int, bytes]]:
        """(connection, t_ns, raw bytes) in time order, merged over rosbag2 storage files."""
        conns = self._connections(topics)
        if not conns:  # rosbags reads every connection when given none
            return
        try:
            if isinstance(self._bag, Reader1):
                yield from self._bag.messages(conns)
                return
            streams = [
                storage.messages(picked)
                for storage in self._bag.storage.storages  # type: ignore[attr-defined]
                if (picked := [c for c in conns if c.owner is storage])
            ]
            unzip = self._bag.compression_mode == "message"
            limit = max_decompressed_bytes() if unzip else 0
            for conn, t_ns, data in heapq.merge(*streams, key=lambda m: m[1]):
                if type(t_ns) is not int:
                    raise ReaderError(f"{self.path}: message on {conn.topic} has a non-integer timestamp {t_ns!r}")
                yield conn, t_ns, decompress_zstd_bytes(data, limit, f"a message on {conn.topic}") if unzip else data
        except DecompressionLimitError as err:
            raise ReaderError(f"{self.path}: {err}") from err
        except self._corrupt_errors as err:
            raise ReaderError(
                f"{self.path}: cannot read messages (rosbags: {type(err).__name__}: {brief(err)})"
            ) from err

    def _typestore(self, conns: list[Connection]) -> Typestore:
        """Types for ``conns`` only: embedded definitions, else the default ROS2 store."""
        store = get_typestore(Stores.EMPTY)
        try:
            for conn in conns:
                if conn.msgdef.format != MessageDefinitionFormat.NONE:
                    store.register(_embedded_types(conn))
            if any(c.msgtype not in store.fielddefs for c in conns):
                default = get_typestore(DEFAULT_ROS2_STORE).fielddefs
                store.register({k: v for k, v in default.items() if k not in store.fielddefs})
        except TypesysError as err:
            names = ", ".join(sorted({c.topic for c in conns}))
            raise ReaderError(f"{self.path}: cannot build message types for {names} (rosbags: {brief(err)})") from err
        return store

    def _stream(self, topics: set[str]) -> Iterator[RawMessage]:
        store = self._typestore(self._connections(topics))
        deserialize = store.deserialize_ros1 if self._ros1 else store.deserialize_cdr
        return (
            (conn.topic, conn.msgtype, t_ns, partial(deserialize, data, conn.msgtype))
            for conn, t_ns, data in self._raw(topics)
        )

    def metadata(self) -> dict[str, str]:
        if not isinstance(self._bag, Reader2):
            return {}
        custom = self._bag.storage.metadata.custom  # type: ignore[attr-defined]
        if not isinstance(custom, dict | None):
            raise ReaderError(f"{self.path}: custom_data of metadata.yaml is not a mapping: {brief(custom)}")
        return {str(k): str(v) for k, v in (custom or {}).items()}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                if self._bag is not None:
                    self._bag.close()
            finally:
                self._remove_unzipped()
