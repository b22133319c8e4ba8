"""Fuzz cases for HDF5 episode files and for decompression bombs, deterministic in (seed file, mutator, seed).

Seed files are written with h5py in the three layouts the HDF5 reader knows (ACT with
uint8 images, ACT with ALOHA's padded JPEGs and ``/compress_len``, robomimic / LIBERO
with gzip-compressed images and a mask). Mutators:

| mutator | what |
| --- | --- |
| `truncate_random`, `bit_flip`, `bit_burst` | the byte mutators of `mutators.py`, on the HDF5 file |
| `h5_reshape` | a dataset replaced by one of another shape, dtype or length |
| `h5_delete` | a dataset, group, mask or attribute removed |
| `h5_attrs` | `env_args`, `problem_info`, `sim`, `success`, mask entries and `compress_len` set to odd values |
| `zstd_bomb` | a rosbag2 zstd file-mode storage file replaced by a small stream that decompresses past |
| | the limit (size declared or not, several frames, cut inside a frame, garbage after) |
| `hdf5_bomb` | gzip-compressed datasets that declare far more rows than the limit allows |

``exercise_any`` reads every supported dataset of every demo (at most three) at 50 Hz.
"""

from __future__ import annotations

import json
import random
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np
from harness import read_records
from mutators import bit_burst, bit_flip, truncate_random

from prowam_data.readers import Hdf5Reader, ReaderError, open_log

BOMB_LIMIT = 4 << 20  # the decompression limit under which the bomb cases run
HDF5_MUTATORS = ("truncate_random", "bit_flip", "bit_burst", "h5_reshape", "h5_delete", "h5_attrs")
BOMB_MUTATORS = ("zstd_bomb", "hdf5_bomb")


class H5Case(NamedTuple):
    seed_file: str  # "act", "act-jpeg", "robomimic", or "ros2-zstd" for zstd bombs
    mutator: str
    seed: int


def write_seeds(dst: Path) -> dict[str, Path]:
    """The seed files under ``dst``: three HDF5 layouts and a zstd file-mode rosbag2 bag."""
    from hdf5_episodes import write_act, write_robomimic
    from synthetic_logs import TYPES, episode_messages

    from prowam_data.readers.logwriter import write_log

    dst.mkdir(parents=True, exist_ok=True)
    seeds = {"act": dst / "act.hdf5", "act-jpeg": dst / "act_jpeg.hdf5", "robomimic": dst / "robomimic.hdf5"}
    write_act(seeds["act"], steps=6)
    write_act(seeds["act-jpeg"], steps=6, compress=True)
    write_robomimic(seeds["robomimic"], lengths=(4, 5, 3), train=(0, 2), success=(True, False, True))
    msgs = episode_messages(0.3)
    topics = {m.topic for m in msgs}
    types = {t: ty for t, ty in TYPES.items() if t in topics}
    seeds["ros2-zstd"] = write_log(dst / "ros2_zstd", "ros2-sqlite3", types, msgs, compression="file")
    return seeds


def plan_cases(per_mutator: int, seed: int) -> list[H5Case]:
    cases = [
        H5Case(name, m, seed * 1_000_003 + i)
        for name in ("act", "act-jpeg", "robomimic")
        for m in HDF5_MUTATORS
        for i in range(per_mutator)
    ]
    cases += [H5Case("ros2-zstd", "zstd_bomb", seed * 1_000_003 + i) for i in range(per_mutator)]
    cases += [H5Case("act", "hdf5_bomb", seed * 1_000_003 + i) for i in range(per_mutator)]
    return cases


def _datasets(f: h5py.File) -> list[str]:
    found: list[str] = []
    f.visititems(lambda name, obj: found.append(name) if isinstance(obj, h5py.Dataset) else None)
    return sorted(found)


def _groups(f: h5py.File) -> list[str]:
    found: list[str] = []
    f.visititems(lambda name, obj: found.append(name) if isinstance(obj, h5py.Group) else None)
    return sorted(found)


def h5_reshape(path: Path, rng: random.Random) -> str:
    with h5py.File(path, "a") as f:
        name = rng.choice(_datasets(f))
        old = f[name]
        rows = old.shape[0] if old.shape else 1
        choices: list[Callable[[], np.ndarray]] = [
            lambda: np.zeros((max(0, rows - rng.randrange(1, 3)), *old.shape[1:]), old.dtype),  # fewer rows
            lambda: np.zeros((rows + 2, *old.shape[1:]), old.dtype),  # more rows
            lambda: np.zeros((rows, 3, 2, 5), np.uint8),  # an "image" with 5 channels
            lambda: np.zeros((rows, 0)),  # rows of nothing
            lambda: np.full((rows, 2), np.nan),  # NaN rows
            lambda: np.array([b"text"] * rows),  # strings
            lambda: np.float64(1.5),  # a scalar
            lambda: np.zeros((0,)),  # no rows at all
            lambda: np.zeros((rows, 2, 3, 4, 5), np.float32),  # 5-D
            lambda: np.zeros((rows, 7), np.uint8),  # uint8 rows (images group: JPEG of zeros)
        ]
        pick = rng.randrange(len(choices))
        data = choices[pick]()
        del f[name]
        f.create_dataset(name, data=data)
    return f"{name} := {data.dtype}{list(np.shape(data))} (choice {pick})"


def h5_delete(path: Path, rng: random.Random) -> str:
    with h5py.File(path, "a") as f:
        names = _datasets(f) + _groups(f)
        attrs = [(g, a) for g in ["/", *_groups(f)] for a in f[g].attrs]
        if attrs and rng.random() < 0.3:
            g, a = rng.choice(attrs)
            del f[g].attrs[a]
            return f"delete attribute {a} of {g}"
        name = rng.choice(names)
        del f[name]
    return f"delete {name}"


ODD_VALUES: list[Any] = [
    "not json {",
    json.dumps({"env_kwargs": {"control_freq": -5}}),
    json.dumps({"env_kwargs": {"control_freq": "fast"}}),
    json.dumps({"env_kwargs": {"control_freq": 1e-9}}),
    json.dumps({"env_kwargs": {"control_freq": 1e12}}),
    json.dumps({"env_kwargs": []}),
    json.dumps([1, 2, 3]),
    json.dumps({"language_instruction": None}),
    json.dumps({"language_instruction": ["a", 3]}),
    json.dumps({"language_instruction": {"nested": "x"}}),
    np.arange(5),
    np.float64(np.nan),
    b"\xff\xfe bytes",
    "",
    True,
]


def h5_attrs(path: Path, rng: random.Random) -> str:
    with h5py.File(path, "a") as f:
        targets = [("/", "sim"), ("/", "compress")]
        if "data" in f:
            targets += [("data", "env_args"), ("data", "problem_info")]
            targets += [(f"data/{d}", "success") for d in f["data"] if isinstance(f["data"][d], h5py.Group)]
        group, attr = rng.choice(targets)
        if rng.random() < 0.25 and "mask" in f:
            mask = rng.choice(list(f["mask"]))
            entries = rng.choice([np.array([b"demo_99"]), np.array([1, 2]), np.array([b""]), np.array(b"demo_0")])
            del f["mask"][mask]
            f["mask"].create_dataset(mask, data=entries)
            return f"mask/{mask} := {entries!r}"
        if rng.random() < 0.25 and "compress_len" in f:
            table = f["compress_len"]
            value = rng.choice([0, -1, np.nan, 1e9, 3.5])
            table[rng.randrange(table.shape[0]), rng.randrange(table.shape[1])] = value
            return f"compress_len cell := {value}"
        value = rng.choice(ODD_VALUES)
        f[group].attrs[attr] = value
    return f"{group}.attrs[{attr!r}] := {value!r}"


def zstd_bomb(bag: Path, rng: random.Random) -> str:
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        from backports import zstd
    (storage,) = bag.glob("*.zstd")
    size = rng.choice([BOMB_LIMIT + 1, 2 * BOMB_LIMIT, 16 * BOMB_LIMIT])
    kind = rng.choice(["declared", "streamed", "frames", "cut", "garbage-after"])
    if kind == "declared":
        data = zstd.compress(bytes(size))
    else:
        comp = zstd.ZstdCompressor()
        data = b"".join(comp.compress(bytes(1 << 20)) for _ in range(size >> 20)) + comp.flush()
        if kind == "frames":  # several frames, each under the limit, together over it
            data = b"".join(zstd.compress(bytes(BOMB_LIMIT // 3)) for _ in range(4))
        elif kind == "cut":
            data = data[: max(1, len(data) - rng.randrange(1, 8))]
        elif kind == "garbage-after":
            data = zstd.compress(bytes(1000)) + bytes(rng.randrange(256) for _ in range(64))
    storage.write_bytes(data)
    return f"{storage.name} := {kind} zstd of {size} bytes ({len(data)} compressed)"


def hdf5_bomb(path: Path, rng: random.Random) -> str:
    rows = rng.choice([10_000, 100_000, 1_000_000])
    with h5py.File(path, "a") as f:
        name = rng.choice(["observations/images/top", "action", "observations/qpos"])
        del f[name]
        shape = (rows, 240, 320, 3) if "images" in name else (rows, 4096)
        dtype = "u1" if "images" in name else "f8"
        chunks = (1, *shape[1:])
        f.create_dataset(name, shape=shape, dtype=dtype, chunks=chunks, compression="gzip", fillvalue=0)
    return f"{name} := gzip {shape} {dtype}"


BYTE_MUTATORS = {"truncate_random": truncate_random, "bit_flip": bit_flip, "bit_burst": bit_burst}
FILE_MUTATORS: dict[str, Callable[[Path, random.Random], str]] = {
    "h5_reshape": h5_reshape,
    "h5_delete": h5_delete,
    "h5_attrs": h5_attrs,
    "zstd_bomb": zstd_bomb,
    "hdf5_bomb": hdf5_bomb,
}


def build_h5_case(case: H5Case, seeds: dict[str, Path], out: Path) -> tuple[Path, str]:
    """Write the mutated file (or bag) of ``case`` under ``out``; returns its path and what changed."""
    src = seeds[case.seed_file]
    rng = random.Random(f"{case.seed_file}|{case.mutator}|{case.seed}")
    out.mkdir(parents=True, exist_ok=True)
    dst = out / src.name
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copyfile(src, dst)
    if case.mutator in BYTE_MUTATORS:
        data, detail = BYTE_MUTATORS[case.mutator](dst.read_bytes(), "hdf5", rng)
        dst.write_bytes(data)
        return dst, detail
    return dst, FILE_MUTATORS[case.mutator](dst, rng)


def exercise_any(path: Path, check: Callable[[ReaderError, Path], None]) -> int:
    """Open, list, read metadata and every supported topic / dataset (HDF5: of each of 3 demos, at 50 Hz).

    ``check`` vets the message of every image that fails to decode (a ReaderError too).
    """
    n = 0
    with open_log(path, rate_hz=50) as reader:
        demos: list[str | None] = list(reader.demos()[:3]) if isinstance(reader, Hdf5Reader) else [None]
        if isinstance(reader, Hdf5Reader) and reader.layout == "robomimic":
            try:
                reader.demos("train", success_only=True)
            except ReaderError as err:
                check(err, path)
    for demo in demos:
        with open_log(path, demo=demo, rate_hz=50) as reader:
            reader.metadata()
            supported = [t.name for t in reader.topics() if t.supported]
            n += read_records(reader, supported, path, check)
    return n
