"""HDF5 episode files: ACT / ALOHA (one file per episode) and robomimic / LIBERO (``data/demo_K``).

Two layouts are recognised by content:

- ``act``: the file is one episode. ``/observations/qpos``, ``/observations/qvel``,
  ``/action`` hold one row per step; ``/observations/images/<cam>`` is ``uint8`` of shape
  ``(T, H, W, 3)``, or ``(T, L)`` JPEG bytes zero-padded to ``L`` when the recorder
  compressed them, with ``/compress_len`` ``(cameras, T)`` giving each image's length (row
  ``i`` of it belongs to the ``i``-th camera in name order). Root attributes such as ``sim``
  and ``compress`` become metadata.
- ``robomimic`` (LIBERO too): ``data/demo_K/obs/<key>``, ``data/demo_K/actions``, one episode
  per demo group; ``data.attrs["env_args"]`` is JSON whose ``env_kwargs.control_freq`` is the
  recording rate; LIBERO adds ``data.attrs["problem_info"]`` (JSON with
  ``language_instruction``); ``mask/<name>`` lists demo names (e.g. ``train``, ``valid``).

One reader reads one episode: the file (act) or one demo group (robomimic, ``demo=``).
Every dataset of the episode group whose rows are numbers or images is a "topic" named by
its path: ``/observations/qpos`` (act, from the root) or ``obs/agentview_rgb`` (robomimic,
relative to the demo group). Rows carry no stamps: row ``k`` gets ``t_ns = k * 1e9 / rate``
(the ``rate_hz`` given, else the file's own). Numeric rows become ``ArrayRecord``s (values
flattened), image rows ``ImageRecord``s (``rgb8`` / ``mono8``, or ``cv2jpeg``: ALOHA's JPEGs decode to
the arrays the recorder encoded, as ACT's own loader reads them).

Sizes are checked before any row is read: an episode whose datasets declare more than the
decompression limit (see :mod:`prowam_data.readers.bounded`), a row or a compressed chunk
over ``MAX_ROW_BYTES`` / ``MAX_CHUNK_BYTES``, fails with one line; rows are then read in
blocks of at most ``READ_BLOCK_BYTES``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np

from prowam_data.readers.base import LogReader, RawMessage
from prowam_data.readers.bounded import DecompressionLimitError, max_decompressed_bytes
from prowam_data.readers.errors import ReaderError, brief
from prowam_data.readers.images import CV2_JPEG
from prowam_data.readers.records import ArrayRecord, ImageRecord, Record, TopicInfo

NS_PER_S = 1_000_000_000
MAX_ROW_BYTES = 256 << 20  # one row (one image) of a dataset
MAX_CHUNK_BYTES = 256 << 20  # one HDF5 chunk, as the filters decompress it
READ_BLOCK_BYTES = 32 << 20  # rows read from a dataset at once
# What h5py raises on damaged files and objects (it maps HDF5's errors onto these).
_H5_ERRORS = (OSError, KeyError, ValueError, RuntimeError, TypeError, IndexError, AttributeError)
_IMAGE_CHANNELS = {1: "mono8", 3: "rgb8", 4: "rgba8"}
JPEG_END = b"\xff\xd9"  # EOI: where each image of a padded JPEG row ends


class Hdf5Dataset(NamedTuple):
    """One dataset of an episode group: its name (the "topic"), kind, and geometry."""

    name: str
    kind: str  # "array" | "image" | "jpeg" | "" (not mappable: strings, scalars, ...)
    shape: tuple[int, ...]
    dtype: str
    chunk_bytes: int  # one chunk, decompressed (0: contiguous)

    @property
    def rows(self) -> int:
        return self.shape[0] if self.shape else 0

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.shape[1:], dtype=np.int64)) * np.dtype(self.dtype).itemsize if self.shape else 0

    @property
    def msgtype(self) -> str:
        return f"hdf5/{self.kind or 'other'} {self.dtype}{list(self.shape)}"


def natural_key(name: str) -> list[Any]:
    """demo_2 before demo_10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _text(value: Any) -> str:
    if isinstance(value, bytes | np.bytes_):
        return bytes(value).decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        return json.dumps(value.tolist())
    if isinstance(value, np.generic):
        return str(value.item())
    return str(value)


def _flatten(prefix: str, value: Any, out: dict[str, str]) -> None:
    """``out[prefix] = text``; JSON objects also as ``prefix.key`` (lists of words joined, as LIBERO's)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}", v, out)
        out.setdefault(prefix, json.dumps(value, sort_keys=True))
        return
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        out[prefix] = " ".join(value) if any(len(v) > 1 for v in value) else "".join(value)
        return
    text = value if isinstance(value, str) else _text(value)
    out[prefix] = text
    if isinstance(value, str) and text.lstrip().startswith("{"):
        try:
            parsed = json.loads(text)
        except ValueError:
            return
        if isinstance(parsed, dict):
            for k, v in parsed.items():
                _flatten(f"{prefix}.{k}", v, out)


def known_layout(path: Path) -> str:
    """The file's layout ("act" or "robomimic"); "" when h5py cannot open it or it has neither."""
    try:
        with h5py.File(path, "r") as f:
            return _layout(f)
    except (ReaderError, *_H5_ERRORS):
        return ""


def _layout(f: h5py.File) -> str:
    data = f.get("data")
    if isinstance(data, h5py.Group) and any(
        isinstance(g, h5py.Group) and ("actions" in g or "obs" in g) for g in data.values()
    ):
        return "robomimic"
    if "observations" in f or "action" in f:
        return "act"
    raise ReaderError(
        f"{f.filename}: HDF5 file in no known layout (ACT: /observations, /action; "
        f"robomimic: data/demo_K/obs, data/demo_K/actions); it has: {', '.join(sorted(f.keys())) or 'nothing'}"
    )


class Hdf5Reader(LogReader):
    """One episode of an HDF5 file: the whole file (ACT) or one ``data/<demo>`` group (robomimic)."""

    def __init__(self, path: Path | str, demo: str | None = None, rate_hz: float | None = None) -> None:
        self.path = Path(path)
        try:
            self._file = h5py.File(self.path, "r")
        except _H5_ERRORS as err:
            raise ReaderError(f"{self.path}: truncated or corrupt HDF5 file (h5py: {brief(err)})") from err
        try:
            with self._errors("read the file's layout"):
                self.layout = _layout(self._file)
                self.format = f"hdf5-{self.layout}"
                self._demos = self._list_demos()
                if self.layout == "robomimic":
                    if not self._demos:
                        raise ReaderError(f"{self.path}: data holds no demo groups")
                    self.demo = demo or self._demos[0]
                    if self.demo not in self._demos:
                        raise ReaderError(
                            f"{self.path}: no demo {self.demo!r} in data (demos: {', '.join(self._demos[:10])}"
                            f"{', ...' if len(self._demos) > 10 else ''})"
                        )
                    self._group = self._file["data"][self.demo]
                else:
                    self.demo = ""
                    self._group = self._file
                self._datasets = self._scan()
                self.file_rate_hz = self._file_rate()
            self.rate_hz = float(rate_hz) if rate_hz else self.file_rate_hz
        except BaseException:
            self._file.close()
            raise
        self._closed = False

    # --- file structure -------------------------------------------------------------------
    @contextmanager
    def _errors(self, what: str) -> Iterator[None]:
        try:
            yield
        except ReaderError:
            raise
        except _H5_ERRORS as err:
            raise ReaderError(f"{self.path}: cannot {what} (h5py: {type(err).__name__}: {brief(err)})") from err

    def _list_demos(self) -> list[str]:
        if self.layout != "robomimic":
            return [""]
        data = self._file["data"]
        return sorted((k for k, v in data.items() if isinstance(v, h5py.Group)), key=natural_key)

    @property
    def where(self) -> str:
        return f"data/{self.demo}" if self.demo else "the file"

    def demos(self, mask: str = "", success_only: bool = False) -> list[str]:
        """Demo groups (robomimic; [""] for ACT), in natural order, filtered by ``mask/<mask>`` and success."""
        names = list(self._demos)
        if mask and self.layout == "robomimic":
            with self._errors(f"read mask/{mask}"):
                masks = self._file.get("mask")
                if not isinstance(masks, h5py.Group) or mask not in masks:
                    have = ", ".join(sorted(masks.keys())) if isinstance(masks, h5py.Group) else "no mask group"
                    raise ReaderError(f"{self.path}: no mask/{mask} ([hdf5] mask; the file has: {have})")
                listed = {_text(v) for v in np.asarray(masks[mask][()]).reshape(-1)}
            if unknown := sorted(listed - set(names), key=natural_key):
                raise ReaderError(f"{self.path}: mask/{mask} lists demos not in data: {', '.join(unknown[:5])}")
            names = [n for n in names if n in listed]
        if success_only:
            names = [n for n in names if self.success(n) is not False]
        return names

    def success(self, demo: str | None = None) -> bool | None:
        """The demo's recorded success flag (attribute ``success``), None where the file records none."""
        with self._errors("read the success flag"):
            group = self._file["data"][demo or self.demo] if self.layout == "robomimic" else self._file
            if "success" not in group.attrs:
                return None
            return bool(np.asarray(group.attrs["success"]).reshape(-1)[0])

    def _scan(self) -> dict[str, Hdf5Dataset]:
        found: dict[str, Hdf5Dataset] = {}
        prefix = "/" if self.layout == "act" else ""

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                found[prefix + name] = self._describe(prefix + name, obj)

        self._group.visititems(visit)
        return dict(sorted(found.items()))

    def _describe(self, name: str, ds: h5py.Dataset) -> Hdf5Dataset:
        shape = tuple(int(n) for n in ds.shape or ())
        dtype = ds.dtype
        chunk_bytes = int(np.prod(ds.chunks, dtype=np.int64)) * dtype.itemsize if ds.chunks else 0
        kind = ""
        if len(shape) >= 1 and dtype.kind in "biuf" and name != "/compress_len":
            parent = name.rsplit("/", 2)[-2] if name.count("/") >= 1 else ""
            if dtype == np.uint8 and len(shape) == 4 and shape[-1] in _IMAGE_CHANNELS:
                kind = "image"
            elif dtype == np.uint8 and len(shape) == 3:
                kind = "image"  # (T, H, W): one channel
            elif dtype == np.uint8 and len(shape) == 2 and parent == "images":
                kind = "jpeg"  # ACT's compressed images: (T, padded length)
            elif len(shape) <= 2:
                kind = "array"
        return Hdf5Dataset(name, kind, shape, str(dtype), chunk_bytes)

    def _file_rate(self) -> float:
        data = self._file.get("data") if self.layout == "robomimic" else None
        if data is None or "env_args" not in data.attrs:
            return 0.0
        try:
            env_args = json.loads(_text(data.attrs["env_args"]))
            freq = env_args.get("env_kwargs", {}).get("control_freq", 0)
            return float(freq) if isinstance(freq, int | float) and freq > 0 else 0.0
        except (ValueError, AttributeError, TypeError):
            return 0.0

    # --- LogReader ------------------------------------------------------------------------
    def _catalog(self) -> dict[str, str]:
        return {name: d.msgtype for name, d in self._datasets.items()}

    def _t_ns(self, k: int | np.ndarray) -> Any:
        milli_hz = round(self.rate_hz * 1000)
        return (k * NS_PER_S * 1000) // milli_hz

    def _stats(self) -> dict[str, tuple[int, int | None, int | None]]:
        return {
            name: (d.rows, *((0, int(self._t_ns(d.rows - 1))) if self.rate_hz and d.rows else (None, None)))
            for name, d in self._datasets.items()
        }

    def topics(self) -> list[TopicInfo]:
        stats = self._stats()
        return [TopicInfo(name, d.msgtype, *stats[name], bool(d.kind)) for name, d in self._datasets.items()]

    def dataset(self, name: str) -> Hdf5Dataset:
        return self._datasets[name]

    def _stream(self, topics: set[str]) -> Iterator[RawMessage]:  # pragma: no cover - messages() is overridden
        raise NotImplementedError("Hdf5Reader yields records directly")

    def messages(self, topics: Collection[str], stamps_only: Collection[str] = ()) -> Iterator[Record]:
        """Rows of ``topics`` (dataset names) in step order; every check runs before the first row.

        Image datasets named in ``stamps_only`` are not read: their records have empty ``data``.
        """
        wanted = sorted(set(topics))
        if missing := [t for t in wanted if t not in self._datasets]:
            raise ReaderError(
                f"{self.path}: dataset(s) not in {self.where}: {', '.join(missing)} "
                f"(it has: {', '.join(self._datasets) or 'no datasets'})"
            )
        if bad := [t for t in wanted if not self._datasets[t].kind]:
            d = self._datasets[bad[0]]
            raise ReaderError(
                f"{self.path}: {d.name} ({d.dtype}, shape {list(d.shape)}) is neither numeric rows nor images"
            )
        if not wanted:
            return iter(())
        if not self.rate_hz:
            raise ReaderError(f"{self.path}: the file records no rate for its rows; set [hdf5] rate_hz")
        sets = [self._datasets[t] for t in wanted]
        if len({d.rows for d in sets}) > 1:
            lengths = ", ".join(f"{d.name} {d.rows}" for d in sets)
            raise ReaderError(f"{self.path}: datasets of {self.where} have different lengths (rows: {lengths})")
        self._check_sizes(sets)
        jpeg_len = self._jpeg_lengths(sets)
        skip = {t for t in stamps_only if t in self._datasets and self._datasets[t].kind in ("image", "jpeg")}
        return self._rows(sets, jpeg_len, skip)

    def _check_sizes(self, sets: list[Hdf5Dataset]) -> None:
        try:
            limit = max_decompressed_bytes()
        except DecompressionLimitError as err:
            raise ReaderError(f"{self.path}: {err}") from err
        for d in sets:
            if d.row_bytes > MAX_ROW_BYTES:
                raise ReaderError(f"{self.path}: {d.name} rows are {d.row_bytes} bytes each (limit {MAX_ROW_BYTES})")
            if d.chunk_bytes > MAX_CHUNK_BYTES:
                raise ReaderError(
                    f"{self.path}: {d.name} has {d.chunk_bytes}-byte chunks, decompressed (limit {MAX_CHUNK_BYTES})"
                )
        total = sum(d.rows * d.row_bytes for d in sets)
        if total > limit:
            raise ReaderError(
                f"{self.path}: {self.where} declares {total} bytes of rows, over the decompression limit of "
                f"{limit} bytes (PROWAM_MAX_DECOMPRESSED_BYTES)"
            )

    def _jpeg_lengths(self, sets: list[Hdf5Dataset]) -> dict[str, np.ndarray]:
        """Per JPEG camera: the length of each of its images (``/compress_len``), or the padded length."""
        cams = [d for d in sets if d.kind == "jpeg"]
        if not cams:
            return {}
        with self._errors("read /compress_len"):
            if "compress_len" not in self._file:
                return {d.name: np.full(d.rows, d.shape[1], dtype=np.int64) for d in cams}
            raw = self._file["compress_len"]
            group = [n for n, d in self._datasets.items() if d.kind == "jpeg" and n.startswith("/observations/images/")]
            if raw.ndim != 2 or raw.shape[0] != len(group) or raw.shape[1] != cams[0].rows:
                raise ReaderError(
                    f"{self.path}: /compress_len has shape {list(raw.shape)}, expected "
                    f"[{len(group)} cameras, {cams[0].rows} steps]"
                )
            table = np.asarray(raw[()])
        out: dict[str, np.ndarray] = {}
        for d in cams:
            lengths = table[group.index(d.name)] if d.name in group else np.full(d.rows, d.shape[1])
            if not (np.isfinite(lengths).all() and (lengths > 0).all() and (lengths <= d.shape[1]).all()):
                raise ReaderError(
                    f"{self.path}: /compress_len gives {d.name} lengths outside 1..{d.shape[1]} "
                    f"(min {lengths.min()}, max {lengths.max()})"
                )
            out[d.name] = lengths.astype(np.int64)
        return out

    def _blocks(self, d: Hdf5Dataset) -> Iterator[np.ndarray]:
        """The rows of ``d`` in blocks of at most READ_BLOCK_BYTES (whole chunks where they fit)."""
        ds = self._group[d.name.lstrip("/")] if self.layout == "act" else self._group[d.name]
        step = max(1, READ_BLOCK_BYTES // max(1, d.row_bytes))
        if ds.chunks and ds.chunks[0] > 1:
            step = max(ds.chunks[0], step - step % ds.chunks[0])
        for a in range(0, d.rows, step):
            b = min(d.rows, a + step)
            with self._errors(f"read {d.name} rows {a}..{b - 1}"):
                block = np.asarray(ds[a:b])
            if block.shape[0] != b - a:
                raise ReaderError(f"{self.path}: {d.name} gave {block.shape[0]} rows for rows {a}..{b - 1}")
            yield block

    def _rows(self, sets: list[Hdf5Dataset], jpeg_len: dict[str, np.ndarray], skip: set[str]) -> Iterator[Record]:
        blocks = {d.name: self._blocks(d) for d in sets if d.name not in skip}
        current: dict[str, tuple[int, np.ndarray]] = {}  # name -> (first row of the block, block)
        for k in range(sets[0].rows):
            t_ns = int(self._t_ns(k))
            for d in sets:
                if d.name in skip:  # stamps only: the rows are not read
                    yield self._stamp_record(d, t_ns)
                    continue
                start, block = current.get(d.name, (0, np.empty((0,))))
                if k >= start + len(block):
                    start, block = k, next(blocks[d.name])
                    current[d.name] = (start, block)
                row = block[k - start]
                yield self._record(d, row, k, t_ns, jpeg_len)

    def _stamp_record(self, d: Hdf5Dataset, t_ns: int) -> ImageRecord:
        if d.kind == "jpeg":
            return ImageRecord(d.name, t_ns, None, CV2_JPEG, 0, 0, 0, b"")
        h, w = d.shape[1], d.shape[2]
        channels = d.shape[3] if len(d.shape) == 4 else 1
        return ImageRecord(d.name, t_ns, None, _IMAGE_CHANNELS[channels], w, h, w * channels, b"")

    def _record(self, d: Hdf5Dataset, row: np.ndarray, k: int, t_ns: int, jpeg_len: dict[str, np.ndarray]) -> Record:
        if d.kind == "array":
            return ArrayRecord(d.name, t_ns, None, np.asarray(row, dtype=np.float64).reshape(-1))
        if d.kind == "jpeg":
            data = np.ascontiguousarray(row[: int(jpeg_len[d.name][k])]).tobytes()
            if not data.endswith(JPEG_END):  # compress_len rows in another camera order: the padded row decodes too
                data = np.ascontiguousarray(row).tobytes()
            return ImageRecord(d.name, t_ns, None, CV2_JPEG, 0, 0, 0, data)
        h, w = int(row.shape[0]), int(row.shape[1])
        channels = int(row.shape[2]) if row.ndim == 3 else 1
        data = np.ascontiguousarray(row).tobytes()
        return ImageRecord(d.name, t_ns, None, _IMAGE_CHANNELS[channels], w, h, w * channels, data)

    def metadata(self) -> dict[str, str]:
        """Attributes of the root, of ``data`` and of the demo group (later ones win), as text.

        JSON attributes are also flattened: ``problem_info.language_instruction``,
        ``env_args.env_kwargs.control_freq``.
        """
        out: dict[str, str] = {}
        with self._errors("read attributes"):
            groups = [self._file]
            if self.layout == "robomimic":
                groups += [self._file["data"], self._group]
            for g in groups:
                for key in sorted(g.attrs.keys()):
                    _flatten(key, g.attrs[key], out)
        if self.layout == "robomimic":
            out["demo"] = self.demo
            out["demos"] = str(len(self._demos))
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._file.close()


__all__ = ["Hdf5Dataset", "Hdf5Reader", "known_layout", "natural_key"]
