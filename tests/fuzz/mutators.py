"""Mutation strategies for the reader fuzz harness, deterministic for a given seed.

A ``Case`` names a seed log, a mutator and an integer seed; ``build_case`` writes the
mutated log under a work directory and returns its path. Nothing here reads the clock
or the global ``random`` state, so ``(seed log, mutator, seed)`` replays a case exactly.

Seed logs are real logs (``sample_data`` episodes, ``shared/realdata``) copied to tmp;
mutators work on their bytes with knowledge of the framing of each format:

- ROS1 bag 2.0: after the ``#ROSBAG V2.0\\n`` line, records of
  ``<u32 header_len><header: (<u32 len>name=value)*><u32 data_len><data>``; the header's
  ``op`` field is the record type (2 message, 3 bag header, 4 index, 5 chunk, 6 chunk info,
  7 connection). Uncompressed chunks hold message and connection records in the same framing.
- MCAP: 8 magic bytes, then records of ``<u8 opcode><u64 length><body>``, then the magic
  again; an uncompressed chunk (opcode 0x06) holds records in the same framing.
- rosbag2 sqlite3: a SQLite database (``page_size`` at header offset 16) plus metadata.yaml.
"""

from __future__ import annotations

import io
import os
import random
import shutil
import sqlite3
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import yaml

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_data"
REALDATA = REPO / ".." / "shared" / "realdata"

U32_HUGE = (0xFFFFFFFF, 0xFFFFFFFE, 0x7FFFFFFF, 0x80000000, 0x10000000)
U64_HUGE = (2**63, 2**64 - 1, 2**63 - 1, 0xFFFFFFFF, 2**40)


# ---------------------------------------------------------------------------------------
# Seed logs


@dataclass(frozen=True)
class SeedLog:
    """A log to mutate: ``fmt`` is "ros1" (.bag file), "mcap" (.mcap file) or "ros2" (bag dir)."""

    name: str
    fmt: str
    path: Path

    @property
    def storage_files(self) -> list[Path]:
        """The files whose bytes are mutated: the log itself, or a rosbag2 dir's storage files."""
        if self.fmt != "ros2":
            return [self.path]
        return sorted(p for p in self.path.iterdir() if p.suffix in (".db3", ".mcap", ".zstd"))

    @property
    def storage(self) -> str:
        """ "ros1", "mcap" or, for rosbag2 dirs, "sqlite3" / "mcap" / "zstd" (file-compressed storage)."""
        if self.fmt != "ros2":
            return self.fmt
        return {".db3": "sqlite3", ".mcap": "mcap"}.get(self.storage_files[0].suffix, "zstd")


def sample_seeds(dst: Path) -> list[SeedLog]:
    """Two episodes of each sample format, copied under ``dst``.

    The sample's ROS1 bags (bz2 chunks) and rosbag2 dirs (zstd file mode) are compressed, so
    the first episode of each is mutated as committed and the second is rewritten
    uncompressed first (``sample-*-raw``): record-aware mutators then reach the ROS1
    message records inside chunks, and ``sqlite_tables`` the .db3.
    """
    seeds = []
    for fmt, sub, names in (
        ("ros1", "ros1", ("episode_000.bag", "episode_003.bag")),
        ("mcap", "mcap", ("episode_000.mcap", "episode_003.mcap")),
        ("ros2", "ros2_sqlite3", ("episode_000", "episode_001")),
    ):
        for i, name in enumerate(names):
            src = SAMPLE / sub / name
            raw = i == 1 and fmt != "mcap"
            out = dst / f"sample-{sub}-{name}{'-raw' if raw else ''}"
            if raw:
                uncompressed_copy(src, out)
            elif src.is_dir():
                shutil.copytree(src, out)
            else:
                shutil.copyfile(src, out)
            seeds.append(SeedLog(f"sample/{sub}/{name}{' (uncompressed)' if raw else ''}", fmt, out))
    return seeds


def uncompressed_copy(src: Path, dst: Path) -> None:
    """A compressed ROS1 bag or zstd file-mode rosbag2 dir ``src`` written uncompressed to ``dst``."""
    if src.is_file():  # ROS1: the same connections and raw messages, in uncompressed chunks
        from rosbags.rosbag1 import Reader, Writer

        with Reader(src) as reader, Writer(dst) as writer:
            conns = {
                c.id: writer.add_connection(
                    c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest, callerid=c.ext.callerid
                )
                for c in reader.connections
            }
            for conn, t_ns, data in reader.messages():
                writer.write(conns[conn.id], t_ns, data)
        return
    # rosbag2, as `ros2 bag decompress` leaves it: plain storage files, no compression fields
    from backports import zstd

    dst.mkdir()
    meta = yaml.safe_load((src / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    names = []
    for entry in info["files"]:
        name = entry["path"].removesuffix(".zstd")
        (dst / name).write_bytes(zstd.decompress((src / entry["path"]).read_bytes()))
        entry["path"] = name
        names.append(name)
    info["relative_file_paths"] = names
    info["compression_format"] = ""
    info["compression_mode"] = ""
    (dst / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


def realdata_dir() -> Path | None:
    """shared/realdata next to the repo; ``PROWAM_FUZZ_REALDATA`` overrides it (a missing path: none)."""
    if "PROWAM_FUZZ_REALDATA" in os.environ:
        cand = Path(os.environ["PROWAM_FUZZ_REALDATA"])
        return cand.resolve() if cand.is_dir() else None
    for cand in (REALDATA,):
        if cand.is_dir():
            return cand.resolve()
    return None


def realdata_seeds(dst: Path) -> list[SeedLog]:
    """The real ROS1 bags and rosbag2 dirs of shared/realdata (empty list when absent)."""
    root = realdata_dir()
    if root is None:
        return []
    seeds = []
    for bag in sorted((root / "ros1-jsk_pr2eus").glob("*.bag")):
        out = dst / f"real-{bag.name}"
        shutil.copyfile(bag, out)
        seeds.append(SeedLog(f"realdata/{bag.name}", "ros1", out))
    for bag in sorted((root / "ros2-rosbag2").glob("*/metadata.yaml")):
        out = dst / f"real-{bag.parent.name}"
        shutil.copytree(bag.parent, out, ignore=shutil.ignore_patterns("*-shm", "*-wal"))
        out.chmod(0o755)
        for p in out.iterdir():
            p.chmod(0o644)
        seeds.append(SeedLog(f"realdata/{bag.parent.name}", "ros2", out))
        for mcap in sorted(out.glob("*.mcap"))[:1]:  # the storage file alone, as a standalone MCAP
            seeds.append(SeedLog(f"realdata/{bag.parent.name}/{mcap.name}", "mcap", mcap))
    return seeds


# ---------------------------------------------------------------------------------------
# Record framing


class Rec(NamedTuple):
    """One framed record: byte span, type, nesting depth and where its length fields are."""

    start: int
    end: int
    op: int
    depth: int
    len_fields: tuple[tuple[int, int], ...]  # (offset, width in bytes) of each length field
    parent: int  # index of the enclosing chunk record, -1 at top level


def _u32(data: bytes, pos: int) -> int:
    return struct.unpack_from("<I", data, pos)[0]


def _u64(data: bytes, pos: int) -> int:
    return struct.unpack_from("<Q", data, pos)[0]


def ros1_fields(header: bytes) -> list[tuple[bytes, bytes]]:
    fields, pos = [], 0
    while pos + 4 <= len(header):
        size = _u32(header, pos)
        name, _, value = header[pos + 4 : pos + 4 + size].partition(b"=")
        fields.append((name, value))
        pos += 4 + size
    return fields


def ros1_header(fields: list[tuple[bytes, bytes]]) -> bytes:
    return b"".join(struct.pack("<I", len(n) + 1 + len(v)) + n + b"=" + v for n, v in fields)


def ros1_records(data: bytes) -> list[Rec]:
    """Top-level records and the records inside uncompressed chunks."""
    out: list[Rec] = []

    def walk(pos: int, end: int, depth: int, parent: int) -> None:
        while pos + 8 <= end:
            hlen = _u32(data, pos)
            hend = pos + 4 + hlen
            if hend + 4 > end:
                return
            fields = dict(ros1_fields(data[pos + 4 : hend]))
            dend = hend + 4 + _u32(data, hend)
            if dend > end:
                return
            op = fields.get(b"op", b"\0")[:1]
            lens = ((pos, 4), (hend, 4)) + (((pos + 4, 4),) if hlen >= 4 else ())
            out.append(Rec(pos, dend, op[0] if op else 0, depth, lens, parent))
            if depth == 0 and op == b"\x05" and fields.get(b"compression") == b"none":
                walk(hend + 4, dend, 1, len(out) - 1)
            pos = dend

    walk(data.index(b"\n") + 1 if b"\n" in data[:16] else 13, len(data), 0, -1)
    return out


def mcap_records(data: bytes) -> list[Rec]:
    """Top-level records (up to the footer) and the records inside uncompressed chunks."""
    out: list[Rec] = []

    def walk(pos: int, end: int, depth: int, parent: int) -> None:
        while pos + 9 <= end:
            op, length = data[pos], _u64(data, pos + 1)
            rend = pos + 9 + length
            if rend > end:
                return
            out.append(Rec(pos, rend, op, depth, ((pos + 1, 8),), parent))
            if depth == 0 and op == 0x06:  # chunk: start, end, size (u64 x3), crc u32, compression, records
                body = pos + 9 + 28
                clen = _u32(data, body) if body + 4 <= rend else 0
                comp = data[body + 4 : body + 4 + clen]
                rec_len_at = body + 4 + clen
                out[-1] = out[-1]._replace(len_fields=((pos + 1, 8), (pos + 9 + 16, 8)))  # + uncompressed_size
                if comp == b"" and rec_len_at + 8 <= rend:
                    out[-1] = out[-1]._replace(len_fields=((pos + 1, 8), (pos + 9 + 16, 8), (rec_len_at, 8)))
                    walk(rec_len_at + 8, min(rend, rec_len_at + 8 + _u64(data, rec_len_at)), 1, len(out) - 1)
            if op == 0x02:  # footer
                return
            pos = rend

    walk(8, len(data), 0, -1)
    return out


def sqlite_boundaries(data: bytes) -> list[int]:
    page = struct.unpack_from(">H", data, 16)[0] if len(data) >= 18 else 4096
    page = 65536 if page == 1 else page or 4096
    return list(range(page, len(data), page))


def records_of(kind: str, data: bytes) -> list[Rec]:
    return ros1_records(data) if kind == "ros1" else mcap_records(data) if kind == "mcap" else []


# ---------------------------------------------------------------------------------------
# Byte mutators: (data, kind, rng) -> (mutated data, detail). ``kind`` is ros1, mcap or sqlite3.

ByteMutator = Callable[[bytes, str, random.Random], tuple[bytes, str]]


def boundaries(kind: str, data: bytes) -> list[int]:
    """Every record boundary of the file (starts and ends of records, deduplicated, sorted)."""
    if kind == "sqlite3":
        return sqlite_boundaries(data)
    recs = records_of(kind, data)
    return sorted({r.start for r in recs} | {r.end for r in recs} - {len(data)})


def truncate_at_boundary(data: bytes, kind: str, rng: random.Random, index: int | None = None) -> tuple[bytes, str]:
    cuts = boundaries(kind, data) or [len(data) // 2]
    cut = cuts[index % len(cuts)] if index is not None else rng.choice(cuts)
    return data[:cut], f"truncate at record boundary {cut}"


def truncate_random(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    cut = rng.randrange(0, len(data))
    return data[:cut], f"truncate at byte {cut}"


def bit_flip(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    buf = bytearray(data)
    pos = _interesting_offset(data, kind, rng)
    bit = rng.randrange(8)
    buf[pos] ^= 1 << bit
    return bytes(buf), f"flip bit {bit} of byte {pos}"


def bit_burst(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    buf = bytearray(data)
    start = _interesting_offset(data, kind, rng)
    width = rng.choice((2, 4, 8, 16, 64, 512))
    n = rng.randrange(2, 33)
    for _ in range(n):
        pos = min(len(buf) - 1, start + rng.randrange(width))
        buf[pos] ^= 1 << rng.randrange(8)
    if rng.random() < 0.3:  # a run of random bytes
        for pos in range(start, min(len(buf), start + width)):
            buf[pos] = rng.randrange(256)
    return bytes(buf), f"{n} bit flips within {width} bytes of {start}"


def _interesting_offset(data: bytes, kind: str, rng: random.Random) -> int:
    """Half the time near a record header (where framing and metadata live), else anywhere."""
    recs = records_of(kind, data)
    if recs and rng.random() < 0.5:
        rec = rng.choice(recs)
        return min(len(data) - 1, rec.start + rng.randrange(64))
    if kind == "sqlite3" and rng.random() < 0.3:
        return rng.randrange(min(len(data), 100))  # the database header
    return rng.randrange(len(data))


def _siblings(data: bytes, kind: str, rng: random.Random) -> list[Rec]:
    recs = records_of(kind, data)
    groups: dict[int, list[Rec]] = {}
    for r in recs:
        groups.setdefault(r.parent, []).append(r)
    usable = [g for g in groups.values() if len(g) >= 2]
    return rng.choice(usable) if usable else []


def shuffle_records(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    group = _siblings(data, kind, rng)
    if not group:
        return bit_flip(data, kind, rng)
    k = rng.randrange(2, min(len(group), 12) + 1)
    first = rng.randrange(0, len(group) - k + 1)
    picked = group[first : first + k]
    pieces = [data[r.start : r.end] for r in picked]
    order = list(range(k))
    while order == sorted(order) and k > 1:
        rng.shuffle(order)
    out = data[: picked[0].start] + b"".join(pieces[i] for i in order) + data[picked[-1].end :]
    return out, f"shuffle records {first}..{first + k - 1} of depth {picked[0].depth} as {order}"


def duplicate_record(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    recs = records_of(kind, data)
    if not recs:
        return bit_flip(data, kind, rng)
    i = rng.randrange(len(recs))
    rec = recs[i]
    siblings = [r for r in recs if r.parent == rec.parent]
    at = rng.choice([r.end for r in siblings])
    copy = data[rec.start : rec.end]
    buf = bytearray(data[:at] + copy + data[at:])
    if rec.parent >= 0:  # grow the enclosing chunk's length fields so that the copy stays inside it
        # ROS1: (header_len, data_len, ...) -> data_len; MCAP: (record length, uncompressed_size, records length)
        grow = recs[rec.parent].len_fields[1:2] if kind == "ros1" else recs[rec.parent].len_fields
        for off, width in grow:
            fmt = "<Q" if width == 8 else "<I"
            struct.pack_into(fmt, buf, off, struct.unpack_from(fmt, buf, off)[0] + len(copy))
    return bytes(buf), f"duplicate record {i} (op {rec.op}, depth {rec.depth}) at {at}"


def huge_length(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    buf = bytearray(data)
    if kind == "sqlite3":
        off = rng.choice((16, 28, 32, 36, 40, 52, 56, 60, 96) + tuple(rng.randrange(len(data) - 4) for _ in range(3)))
        value = rng.choice(U32_HUGE)
        struct.pack_into(">I" if off != 16 else ">H", buf, off, value if off != 16 else value & 0xFFFF)
        return bytes(buf), f"sqlite u32 at {off} := {value:#x}"
    recs = records_of(kind, data)
    if not recs:
        return bit_flip(data, kind, rng)
    rec = rng.choice(recs)
    if rng.random() < 0.25:  # a length-like u32 inside the record body (string / array lengths)
        cands = [p for p in range(rec.start + 9, rec.end - 4) if 0 < _u32(data, p) <= rec.end - p]
        if cands:
            off = rng.choice(cands)
            value = rng.choice(U32_HUGE)
            struct.pack_into("<I", buf, off, value)
            return bytes(buf), f"inner u32 length at {off} := {value:#x}"
    off, width = rng.choice(rec.len_fields)
    value = rng.choice(U64_HUGE if width == 8 else U32_HUGE)
    struct.pack_into("<Q" if width == 8 else "<I", buf, off, value)
    return bytes(buf), f"length field at {off} (op {rec.op}) := {value:#x}"


def ros1_connection_metadata(data: bytes, kind: str, rng: random.Random) -> tuple[bytes, str]:
    """Rewrite the connection records of the index section (what readers trust)."""
    recs = [r for r in ros1_records(data) if r.op == 7 and r.depth == 0]
    if not recs:
        return bit_flip(data, kind, rng)
    conns = []
    for r in recs:
        hlen = _u32(data, r.start)
        hdr = ros1_fields(data[r.start + 4 : r.start + 4 + hlen])
        conns.append((r, hdr, ros1_fields(data[r.start + 8 + hlen : r.end])))
    others = sorted({dict(c[2]).get(b"type", b"") for c in conns}) + [b"std_msgs/String", b"sensor_msgs/Image"]
    defs = [dict(c[2]).get(b"message_definition", b"") for c in conns]
    victim = rng.randrange(len(conns))
    r, hdr, body = conns[victim]
    field = rng.choice((b"type", b"md5sum", b"message_definition", b"latching", b"callerid", b"topic", b"conn"))
    value = rng.choice(
        {
            b"type": others + [b"foo_msgs/Bar", b"", b"\xff\xfe", b"a/b/c/d", b"JointState"],
            b"md5sum": [b"0" * 32, b"*", b"", b"\xff" * 32],
            b"message_definition": defs + [b"", b"int32 x\n", b"uint8[] data\nfoo bar baz", b"\xff\xfe", b"MSG: x"],
            b"latching": [b"1", b"x", b"\xff", b"999999999999999999999"],
            b"callerid": [b"", b"\xff"],
            b"topic": [dict(c[1]).get(b"topic", b"/t") for c in conns] + [b"", b"\xff"],
            b"conn": [struct.pack("<I", v) for v in (0, len(conns), 2**32 - 1)] + [b"", b"xx"],
        }[field]
    )
    if field in (b"topic", b"conn"):
        hdr = _set_field(hdr, field, value)
    else:
        body = _set_field(body, field, value)
    if rng.random() < 0.1:  # drop a field altogether
        body = [f for f in body if f[0] != rng.choice((b"type", b"md5sum", b"message_definition"))]
    h, b = ros1_header(hdr), ros1_header(body)
    new = struct.pack("<I", len(h)) + h + struct.pack("<I", len(b)) + b
    return data[: r.start] + new + data[r.end :], f"connection {victim}: {field.decode()} := {value[:40]!r}"


def _set_field(fields: list[tuple[bytes, bytes]], name: bytes, value: bytes) -> list[tuple[bytes, bytes]]:
    out = [(n, value if n == name else v) for n, v in fields]
    return out if any(n == name for n, _ in fields) else out + [(name, value)]


BYTE_MUTATORS: dict[str, ByteMutator] = {
    "truncate_boundary": truncate_at_boundary,
    "truncate_random": truncate_random,
    "bit_flip": bit_flip,
    "bit_burst": bit_burst,
    "shuffle_records": shuffle_records,
    "duplicate_record": duplicate_record,
    "huge_length": huge_length,
}


# ---------------------------------------------------------------------------------------
# Metadata mutators: rosbag2 metadata.yaml and sqlite tables, MCAP schemas and channels


def _random_scalar(rng: random.Random) -> Any:
    return rng.choice((None, "", "x" * 3, -1, 0, 2**64, 1.5, [], {}, [1, 2], {"a": 1}, True, "\xff", "9" * 30))


def mutate_metadata_yaml(text: str, rng: random.Random) -> tuple[str, str]:
    if rng.random() < 0.15:  # damage the YAML text itself
        cut = rng.randrange(len(text))
        if rng.random() < 0.5:
            return text[:cut], f"metadata.yaml truncated at {cut}"
        return text[:cut] + rng.choice(("\t", ": :", "{", "]", "\x00", "&a *b", "- - -")) + text[cut:], "yaml garbage"
    doc = yaml.safe_load(text)
    info = doc["rosbag2_bagfile_information"]
    topics = info.get("topics_with_message_count") or []
    choice = rng.randrange(9)
    if choice == 0 and topics:
        t = rng.choice(topics)["topic_metadata"]
        t["type"] = rng.choice(
            [x["topic_metadata"]["type"] for x in topics]
            + ["sensor_msgs/msg/Image", "foo_msgs/msg/Bar", "", "std_msgs/String", "a/b/c/d", None, 5]
        )
        detail = f"topic {t.get('name')} type := {t['type']!r}"
    elif choice == 1 and topics:
        t = rng.choice(topics)["topic_metadata"]
        t["serialization_format"] = rng.choice(("ros1", "json", "", None, "CDR", 7))
        detail = f"serialization_format := {t['serialization_format']!r}"
    elif choice == 2:
        info["storage_identifier"] = rng.choice(("mcap", "sqlite3", "foo", "", None, 1))
        detail = f"storage_identifier := {info['storage_identifier']!r}"
    elif choice == 3:
        info["version"] = rng.choice((1, 3, 4, 9, 10, 99, -1, "x", None, 2**70))
        detail = f"version := {info['version']!r}"
    elif choice == 4 and topics:
        e = rng.choice(topics)
        e["message_count"] = rng.choice((-1, 0, 2**63, 2**70, "many", None, 1.5))
        detail = f"message_count := {e['message_count']!r}"
    elif choice == 5:
        info["relative_file_paths"] = rng.choice(([], ["nope.db3"], None, "x", [5], ["../metadata.yaml"]))
        detail = f"relative_file_paths := {info['relative_file_paths']!r}"
    elif choice == 6 and topics:
        t = rng.choice(topics)["topic_metadata"]
        t["offered_qos_profiles"] = rng.choice(("- garbage: [", "x", 5, None, [{"history": "?"}], "- {depth: -1}"))
        detail = f"offered_qos_profiles := {t['offered_qos_profiles']!r}"
    elif choice == 7:
        info["compression_mode"], info["compression_format"] = rng.choice(
            (("message", "zstd"), ("file", "zstd"), ("file", "lz4"), ("none", ""), ("MESSAGE", "zstd"), (5, None))
        )
        detail = f"compression := {info['compression_mode']!r}/{info['compression_format']!r}"
    else:  # replace or delete a random key anywhere
        detail = _poke(doc, rng)
    return yaml.safe_dump(doc, sort_keys=False), detail


def _poke(doc: Any, rng: random.Random) -> str:
    path, node = [], doc
    while isinstance(node, dict | list) and node and (not path or rng.random() < 0.7):
        key = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
        path.append(key)
        parent, node = node, node[key]
    if not path:
        return "no-op"
    if isinstance(parent, dict) and rng.random() < 0.4:
        del parent[path[-1]]
        return f"delete {path}"
    parent[path[-1]] = value = _random_scalar(rng)
    return f"{path} := {value!r}"


def mutate_sqlite_tables(db: Path, rng: random.Random) -> str:
    """Wrong connection metadata and odd-typed cells, written with sqlite3 into the .db3."""
    con = sqlite3.connect(db)
    try:
        ids = [r[0] for r in con.execute("SELECT id FROM topics")] or [1]
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        choice = rng.randrange(8)
        tid = rng.choice(ids)
        if choice == 0:
            types = [r[0] for r in con.execute("SELECT type FROM topics")]
            value = rng.choice(types + ["foo_msgs/msg/Bar", "", "sensor_msgs/msg/Image", None, 3])
            con.execute("UPDATE topics SET type=? WHERE id=?", (value, tid))
            detail = f"topics[{tid}].type := {value!r}"
        elif choice == 1:
            value = rng.choice(("ros1", "json", "", None, 0))
            con.execute("UPDATE topics SET serialization_format=? WHERE id=?", (value, tid))
            detail = f"topics[{tid}].serialization_format := {value!r}"
        elif choice == 2:
            value = rng.choice(("- x: [", "garbage", 7, None, b"\xff\x00"))
            con.execute("UPDATE topics SET offered_qos_profiles=? WHERE id=?", (value, tid))
            detail = f"topics[{tid}].offered_qos_profiles := {value!r}"
        elif choice == 3:
            value = rng.choice((None, "", b"\x00", "x" * 5, rng.randrange(10**6)))
            n = rng.choice((1, 7, 31, 101))
            con.execute("UPDATE messages SET data=? WHERE id % ? = 0", (value, n))
            detail = f"messages.data := {value!r} on some rows"
        elif choice == 4:
            value = rng.choice((None, "soon", 1.5e30, -1, 2**63 - 1))
            con.execute("UPDATE messages SET timestamp=? WHERE id % ? = 0", (value, rng.choice((7, 31, 101))))
            detail = f"messages.timestamp := {value!r} on some rows"
        elif choice == 5:
            value = rng.choice((0, 999, -1, None, "x", max(ids) + 1))
            con.execute("UPDATE messages SET topic_id=? WHERE id % ? = 0", (value, rng.choice((7, 31, 101))))
            detail = f"messages.topic_id := {value!r} on some rows"
        elif choice == 6 and "message_definitions" in tables:
            value = rng.choice(("", "int32 x", "uint8[] data\nfoo bar baz", "\x00", None))
            enc = rng.choice(("ros2msg", "ros2idl", "", None, "x"))
            con.execute("UPDATE message_definitions SET encoding=?, encoded_message_definition=?", (enc, value))
            detail = f"message_definitions := {enc!r}/{value!r}"
        else:
            table = rng.choice(sorted(tables))
            con.execute(f'DROP TABLE "{table}"')
            detail = f"drop table {table}"
        con.commit()
    except sqlite3.IntegrityError:  # a NOT NULL / type constraint: drop the topic instead
        con.execute("DELETE FROM topics WHERE id=?", (tid,))
        con.commit()
        detail = f"delete topic {tid}"
    finally:
        con.close()
    return detail


class McapContent(NamedTuple):
    schemas: dict[int, tuple[str, str, bytes]]  # id -> name, encoding, data
    channels: dict[int, tuple[str, str, int, dict[str, str]]]  # id -> topic, msg encoding, schema id, metadata
    messages: list[tuple[int, int, int, int, bytes]]  # channel, sequence, log_time, publish_time, data
    metadata: list[tuple[str, dict[str, str]]]


def read_mcap(data: bytes) -> McapContent:
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels, messages, metadata = {}, {}, [], []
    for rec in StreamReader(io.BytesIO(data), emit_chunks=False).records:
        if isinstance(rec, Schema):
            schemas[rec.id] = (rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, rec.message_encoding, rec.schema_id, dict(rec.metadata))
        elif isinstance(rec, Message):
            messages.append((rec.channel_id, rec.sequence, rec.log_time, rec.publish_time, rec.data))
        elif isinstance(rec, Metadata):
            metadata.append((rec.name, dict(rec.metadata)))
    return McapContent(schemas, channels, messages, metadata)


def write_mcap(content: McapContent, compression: str = "none", chunk_size: int = 1024 * 1024) -> bytes:
    """A valid MCAP of ``content`` (schema and channel ids renumbered in order; dangling ids kept)."""
    from mcap.writer import CompressionType, Writer

    out = io.BytesIO()
    w = Writer(out, compression=CompressionType[compression.upper()], chunk_size=chunk_size)
    w.start(profile="ros2", library="prowam-fuzz")
    sids = {sid: w.register_schema(name, enc, sdata) for sid, (name, enc, sdata) in sorted(content.schemas.items())}
    cids = {
        cid: w.register_channel(topic, enc, sids.get(sid, sid), meta)
        for cid, (topic, enc, sid, meta) in sorted(content.channels.items())
    }
    for cid, seq, log_time, pub, mdata in content.messages:
        w.add_message(cids[cid], log_time, mdata, pub, seq)
    for name, meta in content.metadata:
        w.add_metadata(name, meta)
    w.finish()
    return out.getvalue()


def mcap_metadata(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """Schemas and channels with swapped / wrong encodings, names, data and ids, rewritten as a valid MCAP."""
    content = read_mcap(data)
    schemas, channels = dict(content.schemas), dict(content.channels)
    details = []
    for _ in range(rng.randrange(1, 3)):
        choice = rng.randrange(7)
        if choice == 0 and schemas:
            sid = rng.choice(sorted(schemas))
            name, enc, sdata = schemas[sid]
            enc = rng.choice(("ros1msg", "ros2msg", "ros2idl", "jsonschema", "protobuf", "", "\u00e9"))
            schemas[sid] = (name, enc, sdata)
            details.append(f"schema {sid} encoding := {enc!r}")
        elif choice == 1 and channels:
            cid = rng.choice(sorted(channels))
            topic, enc, sid, meta = channels[cid]
            enc = rng.choice(("cdr", "ros1", "json", "protobuf", "", "CDR"))
            channels[cid] = (topic, enc, sid, meta)
            details.append(f"channel {cid} message_encoding := {enc!r}")
        elif choice == 2 and len(schemas) >= 2:
            a, b = rng.sample(sorted(schemas), 2)
            schemas[a], schemas[b] = (schemas[b][0], *schemas[a][1:]), (schemas[a][0], *schemas[b][1:])
            details.append(f"schema names of {a} and {b} swapped")
        elif choice == 3 and schemas:
            sid = rng.choice(sorted(schemas))
            name, enc, sdata = schemas[sid]
            sdata = rng.choice(
                (b"", b"int32 x", b"uint8[] data\nfoo bar baz", b"\xff\xfe", sdata[: len(sdata) // 2], b"{")
            )
            schemas[sid] = (name, enc, sdata)
            details.append(f"schema {sid} data := {sdata[:30]!r}")
        elif choice == 4 and channels:
            cid = rng.choice(sorted(channels))
            topic, enc, sid, meta = channels[cid]
            sid = rng.choice((0, 999, *schemas))
            channels[cid] = (topic, enc, sid, meta)
            details.append(f"channel {cid} schema_id := {sid}")
        elif choice == 5 and schemas:
            sid = rng.choice(sorted(schemas))
            name = rng.choice(("", "foo_msgs/msg/Bar", "sensor_msgs/msg/Image", "std_msgs/String", "a/b/c/d"))
            schemas[sid] = (name, *schemas[sid][1:])
            details.append(f"schema {sid} name := {name!r}")
        elif channels:
            a = rng.choice(sorted(channels))
            b = rng.choice(sorted(channels))
            channels[a] = (channels[b][0], *channels[a][1:])
            details.append(f"channel {a} topic := that of {b}")
    compression = rng.choice(("none", "zstd", "lz4"))
    out = write_mcap(content._replace(schemas=schemas, channels=channels), compression, rng.choice((4096, 1 << 20)))
    return out, "; ".join(details) + f" ({compression})"


# ---------------------------------------------------------------------------------------
# Images with wrong sizes or encodings, written through prowam_data.readers.logwriter

IMAGE_FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")


def _jpeg(h: int, w: int) -> bytes:
    import cv2
    import numpy as np

    img = (np.arange(h * w * 3, dtype=np.uint32) % 251).astype(np.uint8).reshape(h, w, 3)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _png(h: int, w: int) -> bytes:
    import cv2
    import numpy as np

    return cv2.imencode(".png", np.full((h, w, 3), 7, np.uint8))[1].tobytes()


def _jpeg_claiming(h: int, w: int) -> bytes:
    """A small JPEG whose SOF header declares an h x w picture."""
    data = bytearray(_jpeg(8, 8))
    for i in range(len(data) - 9):
        if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC1, 0xC2):
            struct.pack_into(">HH", data, i + 5, h, w)
            break
    return bytes(data)


def _png_claiming(h: int, w: int) -> bytes:
    data = bytearray(_png(8, 8))
    struct.pack_into(">II", data, 16, w, h)  # IHDR width, height (the CRC is now wrong too)
    return bytes(data)


def bad_image_messages(rng: random.Random) -> tuple[dict[str, str], list[Any], str]:
    from prowam_data.readers.logwriter import LogMessage, header

    raw_t, comp_t = "/camera/image_raw", "/camera/image_raw/compressed"
    types = {raw_t: "sensor_msgs/msg/Image", comp_t: "sensor_msgs/msg/CompressedImage"}
    msgs, details = [], []
    t0 = 1_700_000_000_000_000_000
    for i in range(rng.randrange(1, 5)):
        t = t0 + i * 10_000_000
        h, w = rng.choice(((4, 6), (1, 1), (0, 0), (0, 5), (2**31, 2), (65535, 65535), (3, 2**32 - 1)))
        good = rng.random() < 0.7  # mostly decodable encodings, so that decode_image sees the bad geometry
        bad = ("16UC1", "yuv422", "", "RGB8", "jpeg", "\u00e9")
        enc = rng.choice(("rgb8", "bgr8", "mono8", "rgba8") if good else bad)
        ch = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4}.get(enc, 3)
        step = rng.choice((w * ch, w * ch + 2, max(0, w * ch - 1), 0, 2**32 - 1)) & 0xFFFFFFFF
        size = rng.choice((min(h * step, 4096), 0, 7, 1000, min(h * step, 4096) + 1))
        data = bytes(rng.randrange(256) for _ in range(min(size, 4096)))
        msgs.append(
            LogMessage(
                t,
                raw_t,
                {
                    "header": header(t, "cam"),
                    "height": h & 0xFFFFFFFF,
                    "width": w & 0xFFFFFFFF,
                    "encoding": enc,
                    "is_bigendian": rng.choice((0, 1)),
                    "step": step,
                    "data": data,
                },
            )
        )
        details.append(f"raw {w}x{h} {enc!r} step {step} data {len(data)}")
        fmt = rng.choice(("jpeg", "png", "JPEG", "bmp", "", "rgb8; jpeg compressed bgr8", "tiff"))
        cdata = rng.choice(
            (
                b"",
                bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))),
                _jpeg(6, 9)[: rng.randrange(1, 200)],
                _jpeg(6, 9),
                _png(5, 5),
                _png(5, 5)[:40],
                _jpeg_claiming(30000, 30000),
                _jpeg_claiming(65500, 65500),
                _png_claiming(40000, 40000),
                b"\xff\xd8\xff" + b"\x00" * 50,
            )
        )
        msgs.append(LogMessage(t + 1, comp_t, {"header": header(t, "cam"), "format": fmt, "data": cdata}))
        details.append(f"compressed {fmt!r} {len(cdata)} bytes")
    return types, msgs, "; ".join(details)


# ---------------------------------------------------------------------------------------
# Cases


@dataclass(frozen=True)
class Case:
    """One mutated input: replay it with ``build_case(case, seeds, workdir)``."""

    seed_log: str  # SeedLog.name, or "synth/<format>" for images written through logwriter
    mutator: str
    seed: int
    index: int | None = None  # for systematic mutators (the record boundary to truncate at)

    def __str__(self) -> str:
        idx = "" if self.index is None else f" index={self.index}"
        return f"seed_log={self.seed_log} mutator={self.mutator} seed={self.seed}{idx}"


METADATA_MUTATOR = {"ros1": "ros1_connection", "mcap": "mcap_metadata", "ros2": "ros2_metadata"}
MUTATORS = (*BYTE_MUTATORS, "ros1_connection", "mcap_metadata", "ros2_metadata", "sqlite_tables", "bad_images")


def mutators_for(seed: SeedLog) -> list[str]:
    names = list(BYTE_MUTATORS) + [METADATA_MUTATOR[seed.fmt]]
    if seed.fmt == "ros2" and seed.storage == "sqlite3":
        names.append("sqlite_tables")
    return names


_BYTES_CACHE: dict[Path, bytes] = {}


def _read(path: Path) -> bytes:
    if path not in _BYTES_CACHE:
        _BYTES_CACHE[path] = path.read_bytes()
    return _BYTES_CACHE[path]


def build_case(case: Case, seeds: dict[str, SeedLog], workdir: Path) -> tuple[Path, str]:
    """Write the case's log under ``workdir`` (which must not exist yet); returns (path, detail)."""
    rng = random.Random(f"{case.seed_log}|{case.mutator}|{case.seed}|{case.index}")
    workdir.mkdir(parents=True)
    if case.mutator == "bad_images":
        from prowam_data.readers.logwriter import write_log

        fmt = case.seed_log.removeprefix("synth/")
        types, msgs, detail = bad_image_messages(rng)
        out = workdir / {"ros1": "log.bag", "mcap": "log.mcap"}.get(fmt, "bag")
        write_log(out, fmt, types, msgs)
        if rng.random() < 0.3:  # and some byte damage on top
            target = out if out.is_file() else next(p for p in out.iterdir() if p.suffix in (".db3", ".mcap"))
            kind = {"ros1": "ros1", "mcap": "mcap", "ros2-mcap": "mcap"}.get(fmt, "sqlite3")
            name = rng.choice(("bit_flip", "truncate_random", "huge_length"))
            mutated, more = BYTE_MUTATORS[name](target.read_bytes(), kind, rng)
            target.write_bytes(mutated)
            detail += f"; {more}"
        return out, detail
    seed = seeds[case.seed_log]
    if seed.fmt == "ros2":
        out = workdir / "bag"
        shutil.copytree(seed.path, out)
        targets = [out / p.name for p in seed.storage_files]
    else:
        out = workdir / seed.path.name
        targets = [out]
    target = rng.choice(targets)
    kind = seed.storage if seed.fmt == "ros2" else seed.fmt
    if case.mutator == "ros2_metadata":
        text, detail = mutate_metadata_yaml((out / "metadata.yaml").read_text(), rng)
        (out / "metadata.yaml").write_text(text)
        return out, detail
    if case.mutator == "sqlite_tables":
        return out, mutate_sqlite_tables(target, rng)
    data = _read(seed.path if seed.fmt != "ros2" else seed.path / target.name)
    if case.mutator == "truncate_boundary":
        mutated, detail = truncate_at_boundary(data, kind, rng, case.index)
    elif case.mutator == "ros1_connection":
        mutated, detail = ros1_connection_metadata(data, kind, rng)
    elif case.mutator == "mcap_metadata":
        mutated, detail = mcap_metadata(data, rng)
    else:
        mutated, detail = BYTE_MUTATORS[case.mutator](data, kind, rng)
    target.write_bytes(mutated)
    return out, f"{target.name}: {detail}"
