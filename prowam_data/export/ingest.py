"""``prowam ingest``: logs -> one LeRobot v3.0 dataset, crash-safe and resumable.

Layout while running (``OUT`` is the requested output directory)::

    .OUT.lock                     flock: one writer per output; a killed run holds nothing
    .OUT.prowam-ingest/           work directory, kept until the dataset is in place
        plan.json                 inputs, their sha256 and the mapping (resume checks them)
        shards/000003.tmp/        one-episode LeRobot dataset being written
        shards/000003/            ... renamed once finalized (complete by construction)
        aggregate.tmp/            LeRobot's aggregate_datasets of every shard
    OUT/                          appears by one rename, finished and valid

LeRobot's parquet files are invalid until ``finalize()``, so a dataset is never
resumed in place: each episode is its own finalized shard, and ``--resume`` only
redoes shards that were not renamed into place. A log may hold several episodes
(``[episodes]`` splits, robomimic demo groups): they are planned first
(:mod:`prowam_data.export.parts`) and each is a shard of its own, named ``<log>#<k>``. A kill at any point leaves either
no ``OUT`` or the previous one.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from prowam_data import __version__
from prowam_data.constants import DEFAULT_REPO_PREFIX, PROWAM_META_FILE, PROWAM_META_VERSION
from prowam_data.export.episode import Episode, EpisodeError, iter_frames, read_episode
from prowam_data.export.lerobot_export import preload_lerobot, write_episode_dataset
from prowam_data.export.parts import LogPart, log_parts, open_part, whole
from prowam_data.fsutil import exclusive_lock, replace_dir, write_json_atomic
from prowam_data.mapping import Mapping, MappingError
from prowam_data.mapping.config import NAME_RE
from prowam_data.readers import ReaderError, find_logs
from prowam_data.sync import SyncError

logger = logging.getLogger(__name__)

SHARD_META = "prowam_shard.json"


class IngestError(RuntimeError):
    """An ingest that cannot go on; the message is one line naming the file and the problem."""


@dataclass
class IngestOptions:
    out: Path
    repo_id: str = ""  # default: local/<OUT name>
    workers: int = 1
    resume: bool = False
    skip_bad: bool = False
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if not self.repo_id:
            self.repo_id = f"{DEFAULT_REPO_PREFIX}/{self.out.name}"
        parts = self.repo_id.split("/")
        if len(parts) > 2 or not all(NAME_RE.match(p) for p in parts):
            raise IngestError(f"--repo-id {self.repo_id!r}: expected NAME or OWNER/NAME with [A-Za-z0-9_.-]")
        if self.workers < 1:
            raise IngestError(f"--workers {self.workers}: must be >= 1")


@dataclass
class IngestReport:
    out: Path
    episodes: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    resumed: int = 0  # shards found complete and not redone
    seconds: float = 0.0

    @property
    def frames(self) -> int:
        return sum(int(e["frames"]) for e in self.episodes)


def work_dir_for(out: Path) -> Path:
    return out.parent / f".{out.name}.prowam-ingest"


_DIGESTS: dict[tuple[str, tuple[tuple[str, int, int], ...]], list[dict[str, Any]]] = {}


def log_files(log: Path) -> list[Path]:
    """The files of a log: the file itself, or every file of a bag directory (sorted), sqlite side files left out."""
    files = sorted(p for p in log.rglob("*") if p.is_file()) if log.is_dir() else [log]
    return [p for p in files if not p.name.endswith(("-wal", "-shm"))]  # sqlite side files come and go


def file_digests(log: Path) -> list[dict[str, Any]]:
    """sha256 and size of a log file, or of every file of a bag directory.

    Remembered per process while the files' sizes and mtimes stay the same: the episodes
    cut from one log (HDF5 demos, split demonstrations) hash it once.
    """
    files = log_files(log)
    stats = tuple((str(p), (st := p.stat()).st_size, st.st_mtime_ns) for p in files)
    key = (str(log), stats)
    if key not in _DIGESTS:
        _DIGESTS.clear()  # one log at a time: its parts follow one another
        _DIGESTS[key] = _file_digests(log, files)
    return [dict(d) for d in _DIGESTS[key]]


def _file_digests(log: Path, files: list[Path]) -> list[dict[str, Any]]:
    out = []
    for p in files:
        h = hashlib.sha256()
        with p.open("rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(block)
        out.append(
            {
                "file": str(p.relative_to(log) if log.is_dir() else p.name),
                "sha256": h.hexdigest(),
                "bytes": p.stat().st_size,
            }
        )
    return out


def shard_name(index: int) -> str:
    return f"{index:06d}"


FirstPass = tuple[list[dict[str, Any]], Episode]  # the log's digests and its episode's first pass


def first_pass(part: LogPart, mapping: Mapping) -> FirstPass:
    """What an episode needs before its images: the log's digests and ``read_episode`` (numeric streams,
    stamps, task). Raises what they raise; no side effects, so it may run ahead in another process."""
    digests = file_digests(part.source)
    with open_part(part, mapping) as reader:
        return digests, read_episode(reader, mapping, part.window)


def ingest_one(
    index: int,
    source: Path | LogPart,
    mapping: Mapping,
    shards: Path,
    repo_id: str,
    first: Callable[[], FirstPass] | None = None,
) -> dict[str, Any]:
    """Write one episode (a whole log, or one planned part of it) as the finalized shard ``shards/<index>``.

    ``first``, if given, returns the episode's ``first_pass`` (computed ahead, see ``_Prefetcher``).
    Returns its summary. Raises IngestError naming the episode on any bad input; nothing is left behind then.
    """
    part = source if isinstance(source, LogPart) else whole(Path(source))
    final = shards / shard_name(index)
    tmp = shards / f"{shard_name(index)}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        digests, episode = first() if first is not None else first_pass(part, mapping)
        with open_part(part, mapping) as reader:
            fmt = reader.format
            features = write_episode_dataset(
                tmp, f"{repo_id}_{shard_name(index)}", mapping, episode, iter_frames(reader, mapping, episode)
            )
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise IngestError(f"{part.name}: {err.strerror or err} ({err.filename or part.source})") from err
    except (ReaderError, EpisodeError, SyncError, MappingError) as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise IngestError(_naming(part, str(err))) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary = {
        "episode_index": index,
        "source": part.name,
        "format": fmt,
        "files": digests,
        "task": episode.task,
        "frames": episode.num_frames,
        "start_t_ns": int(episode.grid_t_ns[0]),
        "action_source": episode.action_source,
        "features": {k: {"shape": list(v["shape"]), "names": v["names"]} for k, v in features.items()},
        "sync": episode.report.to_json(),
    }
    if part.name != str(part.source):
        summary["log"] = str(part.source)
        summary["part"] = {k: v for k, v in part.to_json().items() if k not in ("source", "name") and v is not None}
    write_json_atomic(tmp / SHARD_META, summary)
    os.replace(tmp, final)  # the shard exists only once it is complete
    return summary


def _naming(part: LogPart, msg: str) -> str:
    """``msg`` as one line that starts with the episode's name (``<log>#<k>`` for a part)."""
    log = str(part.source)
    if msg.startswith(part.name):
        return msg
    if msg.startswith(log):
        return part.name + msg[len(log) :]
    return f"{part.name}: {msg}"


def plan_parts(logs: list[Path], mapping: Mapping, skipped: list[dict[str, str]] | None) -> list[LogPart]:
    """Every episode of ``logs``; a log that cannot be planned is an IngestError, or (``skipped``) is recorded there."""
    parts: list[LogPart] = []
    for log in logs:
        try:
            parts += log_parts(log, mapping)
        except (ReaderError, EpisodeError, SyncError) as err:
            error = IngestError(_naming(whole(log), str(err)))
            if skipped is None:
                raise error from err
            logger.warning("skipping %s", error)
            skipped.append({"source": str(log), "error": str(error)})
    return parts


def _plan(sources: list[Path], mapping: Mapping, parts: list[LogPart] | None = None) -> dict[str, Any]:
    return {
        "prowam_version": __version__,
        "sources": [str(s) for s in sources],
        "parts": [p.to_json() for p in (parts if parts is not None else [whole(s) for s in sources])],
        "mapping_path": str(mapping.path),
        "mapping_sha256": hashlib.sha256(json.dumps(mapping.raw, sort_keys=True, default=str).encode()).hexdigest(),
    }


def _prepare_work_dir(work: Path, plan: dict[str, Any], resume: bool) -> int:
    """Create or re-use the work directory; returns how many shards are already done."""
    plan_file = work / "plan.json"
    if work.exists() and resume and plan_file.exists():
        old = json.loads(plan_file.read_text())
        for key in ("sources", "mapping_sha256", "parts"):
            if old.get(key, plan[key]) != plan[key]:
                what = {"sources": "inputs", "mapping_sha256": "mapping", "parts": "episodes of the inputs"}[key]
                raise IngestError(
                    f"{work}: the interrupted run used other {what}; rerun without --resume to start over"
                )
        for tmp in (work / "shards").glob("*.tmp"):
            shutil.rmtree(tmp)
        shutil.rmtree(work / "aggregate.tmp", ignore_errors=True)
        return sum(1 for p in (work / "shards").iterdir() if p.is_dir())
    if work.exists():
        if not resume:
            logger.warning("%s: removing the work of an earlier interrupted run (use --resume to continue it)", work)
        shutil.rmtree(work)
    (work / "shards").mkdir(parents=True)
    write_json_atomic(plan_file, plan)
    return 0


def quiet_worker() -> None:
    """In a worker process: the library loggers the CLI quiets (spawned workers start unconfigured)."""
    for noisy in ("lerobot", "datasets", "huggingface_hub", "libav"):
        logging.getLogger(noisy).setLevel(logging.ERROR)


PREFETCH_EPISODES = 4  # first passes computed ahead of the episode being encoded
READ_AHEAD_MIN_BYTES = 16 << 20  # smaller inputs: the helper's start (about 1 s of imports) costs more than it hides


class _Prefetcher:
    """The next episodes' ``first_pass`` in one helper process, ahead of the one this process encodes.

    With one worker, an episode's first pass (reading and converting every numeric message, in
    Python) and its LeRobot writing would otherwise run one after the other; in a helper process
    the first passes overlap with the encoding and, at the start, with this process's import of
    LeRobot. Used for several episodes of at least ``READ_AHEAD_MIN_BYTES`` of logs together. At
    most ``PREFETCH_EPISODES`` results wait at a time. If the helper dies, the first pass is done
    here instead.
    """

    def __init__(self, todo: list[tuple[int, LogPart]], mapping: Mapping) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._pool = cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=quiet_worker)
        self._mapping = mapping
        self._parts = [part for _, part in todo]
        self._futures: dict[int, cf.Future[FirstPass]] = {}
        self._next = 0
        self._broken = False
        self._fill()

    def _fill(self) -> None:
        while not self._broken and self._next < len(self._parts) and len(self._futures) < PREFETCH_EPISODES:
            try:
                self._futures[self._next] = self._pool.submit(first_pass, self._parts[self._next], self._mapping)
            except cf.process.BrokenProcessPool:
                self._broken = True
                return
            self._next += 1

    def result(self, k: int) -> FirstPass:
        """The first pass of the k-th episode of ``todo`` (in order); raises what ``first_pass`` raised."""
        fut = self._futures.pop(k, None)
        try:
            if fut is not None:
                try:
                    return fut.result()
                except cf.process.BrokenProcessPool:
                    self._broken = True
                    logger.warning("the read-ahead process died; reading %s here", self._parts[k].name)
            return first_pass(self._parts[k], self._mapping)
        finally:
            self._fill()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _input_bytes(todo: list[tuple[int, LogPart]]) -> int:
    """Bytes of the distinct logs (files, or every file of a bag directory) behind ``todo``."""
    return sum(p.stat().st_size for log in {part.source for _, part in todo} for p in log_files(log))


def _run_shards(
    todo: list[tuple[int, LogPart]], mapping: Mapping, shards: Path, opts: IngestOptions
) -> Iterator[tuple[int, LogPart, dict[str, Any] | IngestError]]:
    if opts.workers == 1 or len(todo) <= 1:
        ahead = _Prefetcher(todo, mapping) if len(todo) > 1 and _input_bytes(todo) >= READ_AHEAD_MIN_BYTES else None
        try:
            if ahead is not None:
                preload_lerobot()  # while the helper reads the first episodes
            for k, (index, src) in enumerate(todo):
                first = (lambda k=k: ahead.result(k)) if ahead is not None else None
                try:
                    yield index, src, ingest_one(index, src, mapping, shards, opts.repo_id, first)
                except IngestError as err:
                    yield index, src, err
        finally:
            if ahead is not None:
                ahead.close()
        return
    ctx = multiprocessing.get_context("spawn")  # torch and encoder threads do not survive fork
    with cf.ProcessPoolExecutor(max_workers=opts.workers, mp_context=ctx, initializer=quiet_worker) as pool:
        futures = {pool.submit(ingest_one, i, s, mapping, shards, opts.repo_id): (i, s) for i, s in todo}
        try:
            for fut in cf.as_completed(futures):
                index, src = futures[fut]
                try:
                    yield index, src, fut.result()
                except IngestError as err:
                    yield index, src, err
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _aggregate(work: Path, indices: list[int], repo_id: str) -> Path:
    import av
    from lerobot.datasets.aggregate import aggregate_datasets

    # LeRobot restores libav's own stderr logger after each video it touches, and the mp4 muxer of the
    # merge then prints "Starting second pass" per video: that logger prints errors only
    av.logging.set_libav_level(av.logging.ERROR)
    agg = work / "aggregate.tmp"
    shutil.rmtree(agg, ignore_errors=True)
    roots = [work / "shards" / shard_name(i) for i in indices]
    aggregate_datasets(
        repo_ids=[f"{repo_id}_{shard_name(i)}" for i in indices],
        aggr_repo_id=repo_id,
        roots=roots,
        aggr_root=agg,
    )
    return agg


def find_inputs(sources: list[Path], opts: IngestOptions) -> list[Path]:
    """The logs under ``sources``, after checking that ``opts.out`` may be written."""
    out = opts.out
    try:
        logs = find_logs(sources)
    except ReaderError as err:
        raise IngestError(str(err)) from err
    if not logs:
        raise IngestError(
            f"{', '.join(map(str, sources))}: no ROS1 bag, ROS2 bag directory or MCAP file found (nor an HDF5 file)"
        )
    if out.exists() and not opts.overwrite:
        raise IngestError(f"{out}: already exists; pass --overwrite to replace it")
    if out.resolve() in {p.resolve() for p in logs} or any(out.resolve() in p.resolve().parents for p in logs):
        raise IngestError(f"{out}: the output is inside an input")
    return logs


def ingest(sources: list[Path], mapping: Mapping, opts: IngestOptions) -> IngestReport:
    """Ingest every log found under ``sources`` into ``opts.out``."""
    t_start = time.perf_counter()
    out = opts.out
    logs = find_inputs(sources, opts)
    report = IngestReport(out=out)
    with exclusive_lock(out):
        parts = plan_parts(logs, mapping, report.skipped if opts.skip_bad else None)
        work = work_dir_for(out)
        report.resumed = _prepare_work_dir(work, _plan(logs, mapping, parts), opts.resume)
        shards = work / "shards"
        done = {int(p.name): p for p in shards.iterdir() if p.is_dir()}
        todo = [(i, part) for i, part in enumerate(parts) if i not in done]
        summaries: dict[int, dict[str, Any]] = {i: json.loads((p / SHARD_META).read_text()) for i, p in done.items()}
        bar = tqdm(total=len(parts), initial=len(done), desc="Ingesting", unit="episode", disable=not opts.progress)
        try:
            for index, src, result in _run_shards(todo, mapping, shards, opts):
                bar.update(1)
                if isinstance(result, IngestError):
                    if not opts.skip_bad:
                        raise _failed(result, work) from result
                    logger.warning("skipping %s", result)
                    report.skipped.append({"source": src.name, "error": str(result)})
                else:
                    summaries[index] = result
        finally:
            bar.close()
        finish(work, mapping, _mapping_text(mapping), opts.repo_id, summaries, report)
    report.seconds = time.perf_counter() - t_start
    return report


def finish(
    work: Path,
    mapping: Mapping,
    mapping_text: str,
    repo_id: str,
    summaries: dict[int, dict[str, Any]],
    report: IngestReport,
) -> None:
    """Merge the finished shards of ``work`` (``summaries``: index -> shard summary) into ``report.out``.

    The caller holds the output's lock. Fills ``report.episodes``; ``work`` is removed
    once the dataset is in place.
    """
    out = report.out
    if not summaries:
        first = report.skipped[0]["error"] if report.skipped else "no episodes"
        raise IngestError(f"{out}: every input failed; nothing to write ({first})")
    _check_consistent(summaries)
    order = sorted(summaries)
    agg = _aggregate(work, order, repo_id)
    report.episodes = [{**summaries[i], "episode_index": k} for k, i in enumerate(order)]
    meta = {
        "version": PROWAM_META_VERSION,
        "prowam_version": __version__,
        "repo_id": repo_id,
        "ingest": {
            "mapping": mapping.raw,
            "mapping_file": str(mapping.path),
            "mapping_text": mapping_text,
            "robot": {
                "name": mapping.robot.name,
                "urdf": mapping.robot.urdf,
                "ee_frame": mapping.robot.ee_frame,
                "arms": mapping.robot.arms,
            },
            "episodes": report.episodes,
            "skipped": report.skipped,
        },
    }
    write_json_atomic(agg / PROWAM_META_FILE, meta)
    replace_dir(agg, out, work / "previous")
    shutil.rmtree(work)


def _failed(err: IngestError, work: Path) -> IngestError:
    """The error to stop with; finished shards stay in ``work`` for ``--resume``, else it goes."""
    shards = work / "shards"
    if any(p.is_dir() and not p.name.endswith(".tmp") for p in shards.iterdir()):
        return IngestError(f"{err} (finished episodes are kept in {work} for --resume)")
    shutil.rmtree(work, ignore_errors=True)
    return err


def _mapping_text(mapping: Mapping) -> str:
    try:
        return mapping.path.read_text(encoding="utf-8")
    except OSError:
        return ""


def _check_consistent(summaries: dict[int, dict[str, Any]]) -> None:
    """Every episode must have the same features with the same shapes."""
    first_index = min(summaries)
    ref = summaries[first_index]["features"]
    for _, s in sorted(summaries.items()):
        if s["features"] != ref:
            diff = sorted(k for k in set(ref) | set(s["features"]) if ref.get(k) != s["features"].get(k))
            raise IngestError(
                f"{s['source']}: features differ from {summaries[first_index]['source']} at {', '.join(diff)} "
                f"({s['features'].get(diff[0])} vs {ref.get(diff[0])})"
            )


__all__ = [
    "IngestError",
    "IngestOptions",
    "IngestReport",
    "find_inputs",
    "finish",
    "ingest",
    "ingest_one",
    "plan_parts",
]
