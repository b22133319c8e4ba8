"""``prowam ingest --executor local|slurm --tasks N``: ingest beyond one process, run by datatrove.

The pattern of LeRobot's own DROID port (``examples/port_datasets``): a datatrove
pipeline step converts one task's share of the logs into shard datasets, and
LeRobot's ``aggregate_datasets`` merges the shards. datatrove runs the tasks
(``LocalPipelineExecutor`` on this machine, ``SlurmPipelineExecutor`` as a Slurm job
array) and records each finished task, so a rerun launches only unfinished ones.

The work directory is the one of the single-machine ingest (see ``ingest.py``), so
a shard is complete exactly when ``shards/<index>/`` exists, and a rerun skips it
whichever path wrote it::

    .OUT.prowam-ingest/
        plan.json           inputs, mapping text, repo id, task count: all a task needs
        shards/000003/      the log with index 3 as a finalized one-episode dataset
        failed/000005.json  --skip-bad: why log 5 was skipped
        datatrove/          --executor local: datatrove's logging dir (logs/, completions/, stats/)
    OUT.datatrove/          --executor slurm: the same plus the sbatch script, executor.pik and
                            slurm_logs/; kept after the run (the aggregate job logs into aggregate/)

Task ``r`` of ``N`` converts logs ``r, r + N, r + 2N, ...``. The aggregate step
(automatic after ``--executor local``; a dependent one-task Slurm job after the
array with ``--executor slurm``; by hand ``prowam ingest --aggregate --out OUT``)
merges the shards in log order, so the dataset is the one a single process writes.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datatrove.pipeline.base import PipelineStep

from prowam_data.export.ingest import (
    SHARD_META,
    IngestError,
    IngestOptions,
    IngestReport,
    _mapping_text,
    _plan,
    find_inputs,
    finish,
    ingest_one,
    plan_parts,
    quiet_worker,
    shard_name,
    work_dir_for,
)
from prowam_data.export.parts import LogPart, whole
from prowam_data.fsutil import exclusive_lock, write_json_atomic
from prowam_data.mapping import Mapping, MappingError
from prowam_data.mapping.config import parse_mapping

logger = logging.getLogger(__name__)

EXECUTORS = ("local", "slurm")


@dataclass
class ExecutorOptions:
    """How datatrove runs the ingest tasks.

    Args:
        executor: "local" (datatrove's LocalPipelineExecutor) or "slurm" (SlurmPipelineExecutor).
        tasks: how many tasks the logs are split into (datatrove's world size).
        workers: tasks running at once; -1: every task on local, no array limit on Slurm.
        logging_dir: datatrove's logging dir (default: ``datatrove/`` in the work directory for
            local, removed with it; ``OUT.datatrove`` next to the output for Slurm, kept).
        partition, time, cpus_per_task, mem_per_cpu_gb, qos, job_name: the sbatch directives.
        env_command: shell line run before each Slurm task (default: activate this Python's venv).
        sbatch_args: further ``#SBATCH --key=value`` directives.
    """

    executor: str = "local"
    tasks: int = 1
    workers: int = -1
    logging_dir: Path | None = None
    # Slurm only.
    partition: str = ""
    time: str = "04:00:00"  # per task: a few hundred logs at ~1 min per log
    cpus_per_task: int = 2  # one for reading and syncing, one for the video encoder
    mem_per_cpu_gb: int = 2  # the ingest stays under 1.5 GB per process (bench/bench_ingest_scale.py)
    qos: str = ""
    job_name: str = "prowam_ingest"
    env_command: str = ""
    sbatch_args: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise IngestError(f"--executor {self.executor!r}: expected one of {', '.join(EXECUTORS)}")
        if self.tasks < 1:
            raise IngestError(f"--tasks {self.tasks}: must be >= 1")
        if self.workers == 0 or self.workers < -1:
            raise IngestError(f"--workers {self.workers}: must be >= 1 (or -1: no limit)")
        if self.executor == "slurm" and not self.partition:
            raise IngestError("--executor slurm needs --slurm-partition")


@dataclass
class SubmitReport:
    """What ``--executor slurm`` submitted (the tasks run later, on the cluster)."""

    out: Path
    work: Path
    logs: int
    tasks: int
    job_id: str
    aggregate_job_id: str
    launch_script: Path


def datatrove_dir(out: Path, ex: ExecutorOptions) -> Path:
    if ex.logging_dir:
        return Path(ex.logging_dir)
    return work_dir_for(out) / "datatrove" if ex.executor == "local" else out.parent / f"{out.name}.datatrove"


def _read_plan(work: Path) -> dict[str, Any]:
    plan_file = work / "plan.json"
    if not plan_file.is_file():
        raise IngestError(f"{work}: no ingest plan (plan.json); start the ingest with SRC... --mapping M first")
    return json.loads(plan_file.read_text())


def plan_episodes(plan: dict[str, Any]) -> list[LogPart]:
    """The episodes a plan holds (plans written before logs could hold several: one per log)."""
    if "parts" in plan:
        return [LogPart.from_json(p) for p in plan["parts"]]
    return [whole(Path(s)) for s in plan["sources"]]


def plan_mapping(plan: dict[str, Any]) -> Mapping:
    """The mapping recorded in a plan (its TOML text, so tasks on other machines need no file)."""
    path = Path(plan["mapping_path"])
    try:
        return parse_mapping(tomllib.loads(plan["mapping_text"]), path)
    except tomllib.TOMLDecodeError as err:
        raise MappingError(f"{path}: not valid TOML ({err})") from err


def prepare(sources: list[Path], mapping: Mapping, opts: IngestOptions, ex: ExecutorOptions) -> tuple[Path, int]:
    """Create the work directory and its plan, or continue the matching one of an earlier run.

    Returns the work directory and how many shards it holds already. The caller holds
    the output's lock.
    """
    logs = find_inputs(sources, opts)
    work = work_dir_for(opts.out)
    plan_skipped: list[dict[str, str]] = []
    parts = plan_parts(logs, mapping, plan_skipped if opts.skip_bad else None)
    plan = {
        **_plan(logs, mapping, parts),
        "plan_skipped": plan_skipped,
        "mapping_text": _mapping_text(mapping),
        "repo_id": opts.repo_id,
        "skip_bad": opts.skip_bad,
        "tasks": ex.tasks,
    }
    trove = datatrove_dir(opts.out, ex)
    shutil.rmtree(trove / "aggregate" / "completions", ignore_errors=True)  # the merge always runs again
    plan_file = work / "plan.json"
    if plan_file.is_file():
        old = json.loads(plan_file.read_text())
        keys = (("sources", "inputs"), ("mapping_sha256", "mapping"), ("repo_id", "--repo-id"), ("parts", "episodes"))
        for key, what in keys:
            if old.get(key, plan[key]) != plan[key]:  # (a plan of plain --workers has no repo_id)
                raise IngestError(
                    f"{work}: an earlier run used other {what}; finish it with the same arguments "
                    "or remove that directory to start over"
                )
        if old.get("tasks") != ex.tasks:  # other shares per task: datatrove's completions no longer apply
            shutil.rmtree(trove / "completions", ignore_errors=True)
        for tmp in (work / "shards").glob("*.tmp"):
            shutil.rmtree(tmp)
        shutil.rmtree(work / "aggregate.tmp", ignore_errors=True)
    else:
        shutil.rmtree(work, ignore_errors=True)
        shutil.rmtree(trove / "completions", ignore_errors=True)
        (work / "shards").mkdir(parents=True)
    (work / "failed").mkdir(exist_ok=True)
    write_json_atomic(plan_file, plan)
    return work, sum(1 for p in (work / "shards").iterdir() if p.is_dir())


class IngestShards(PipelineStep):
    """datatrove step: task ``rank`` of ``world_size`` converts logs rank, rank + world_size, ..."""

    name = "prowam ingest shards"
    type = "Ingest"

    def __init__(self, work: Path | str) -> None:
        super().__init__()
        self.work = str(work)

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        quiet_worker()
        work = Path(self.work)
        plan = _read_plan(work)
        mapping = plan_mapping(plan)
        logs = plan_episodes(plan)
        shards, failed = work / "shards", work / "failed"
        for index in range(rank, len(logs), world_size):
            if (shards / shard_name(index)).is_dir():
                self.stat_update("shards_skipped")  # complete from an earlier run
                continue
            record = failed / f"{shard_name(index)}.json"
            record.unlink(missing_ok=True)  # a log skipped before is tried again
            with self.track_time():
                try:
                    summary = ingest_one(index, logs[index], mapping, shards, plan["repo_id"])
                except IngestError as err:
                    if not plan["skip_bad"]:
                        raise
                    logger.warning("skipping %s", err)
                    write_json_atomic(record, {"source": logs[index].name, "error": str(err)})
                    self.stat_update("logs_skipped")
                    continue
            self.stat_update("shards_written")
            self.stat_update("frames", value=int(summary["frames"]))


class AggregateShards(PipelineStep):
    """datatrove step (one task): merge the shards once every task has finished."""

    name = "prowam aggregate shards"
    type = "Aggregate"

    def __init__(self, out: Path | str) -> None:
        super().__init__()
        self.out = str(out)

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        if rank == 0:
            aggregate(Path(self.out))


def aggregate(out: Path) -> IngestReport:
    """Merge the shards of the ingest into ``out`` (``prowam ingest --aggregate --out OUT``).

    Fails naming the logs that have neither a finished shard nor a --skip-bad record.
    """
    t_start = time.perf_counter()
    with exclusive_lock(Path(out)):
        report = _aggregate_locked(Path(out))
    report.seconds = time.perf_counter() - t_start
    return report


def _aggregate_locked(out: Path) -> IngestReport:
    work = work_dir_for(out)
    report = IngestReport(out=out)
    plan = _read_plan(work)
    mapping = plan_mapping(plan)
    logs = [p.name for p in plan_episodes(plan)]
    shards, failed = work / "shards", work / "failed"
    summaries: dict[int, dict[str, Any]] = {}
    missing: list[str] = []
    report.skipped += plan.get("plan_skipped", [])
    for index, src in enumerate(logs):
        shard, bad = shards / shard_name(index), failed / f"{shard_name(index)}.json"
        if shard.is_dir():
            summaries[index] = json.loads((shard / SHARD_META).read_text())
        elif bad.is_file():
            report.skipped.append(json.loads(bad.read_text()))
        else:
            missing.append(src)
    if missing:
        raise IngestError(
            f"{out}: {len(missing)} of {len(logs)} logs are not converted yet (first: {missing[0]}); "
            "rerun the ingest command (finished shards are kept) and then --aggregate"
        )
    finish(work, mapping, plan["mapping_text"], plan["repo_id"], summaries, report)
    return report


def make_executors(out: Path, ex: ExecutorOptions) -> tuple[Any, Any]:
    """datatrove executors for the shard tasks and for the aggregate step (None when it runs here).

    Nothing is launched: ``--executor slurm`` submits on ``.run()`` only.
    """
    work = work_dir_for(out)
    trove = datatrove_dir(out, ex)
    if ex.executor == "local":
        from datatrove.executor import LocalPipelineExecutor

        shard_exec = LocalPipelineExecutor(
            pipeline=[IngestShards(work)],
            tasks=ex.tasks,
            workers=ex.workers,
            logging_dir=str(trove),
            start_method="spawn",  # torch and encoder threads do not survive fork
        )
        return shard_exec, None
    from datatrove.executor.slurm import SlurmPipelineExecutor

    activate = Path(sys.prefix) / "bin" / "activate"
    env_command = ex.env_command or (f"source {activate}" if activate.is_file() else "")
    common = {
        "time": ex.time,
        "partition": ex.partition,
        "cpus_per_task": ex.cpus_per_task,
        "mem_per_cpu_gb": ex.mem_per_cpu_gb,
        "qos": ex.qos,
        "env_command": env_command,
        "sbatch_args": dict(ex.sbatch_args),
    }
    shard_exec = SlurmPipelineExecutor(
        pipeline=[IngestShards(work)],
        tasks=ex.tasks,
        workers=ex.workers,
        job_name=ex.job_name,
        logging_dir=str(trove),
        **common,
    )
    agg_exec = SlurmPipelineExecutor(
        pipeline=[AggregateShards(out)],
        tasks=1,
        job_name=f"{ex.job_name}_aggregate",
        logging_dir=str(trove / "aggregate"),
        depends=shard_exec,
        **common,
    )
    return shard_exec, agg_exec


def ingest_distributed(
    sources: list[Path], mapping: Mapping, opts: IngestOptions, ex: ExecutorOptions
) -> IngestReport | SubmitReport:
    """Run (local) or submit (slurm) the shard tasks; the local run aggregates at the end."""
    t_start = time.perf_counter()
    with exclusive_lock(opts.out):  # held on this machine for the whole local run
        work, resumed = prepare(sources, mapping, opts, ex)
        shard_exec, agg_exec = make_executors(opts.out, ex)
        if agg_exec is None:
            try:
                shard_exec.run()
            except IngestError as err:
                raise IngestError(f"{err} (finished shards are kept in {work}; rerun to continue)") from err
            report = _aggregate_locked(opts.out)
            report.resumed = resumed
            report.seconds = time.perf_counter() - t_start
            return report
    agg_exec.run()  # submits its dependency (the shard job array) first, then itself
    return SubmitReport(
        out=opts.out,
        work=work,
        logs=len(_read_plan(work)["sources"]),
        tasks=ex.tasks,
        job_id=str(shard_exec.job_id),
        aggregate_job_id=str(agg_exec.job_id),
        launch_script=datatrove_dir(opts.out, ex) / "launch_script.slurm",
    )


__all__ = [
    "EXECUTORS",
    "AggregateShards",
    "ExecutorOptions",
    "IngestShards",
    "SubmitReport",
    "aggregate",
    "datatrove_dir",
    "ingest_distributed",
    "make_executors",
    "prepare",
]
