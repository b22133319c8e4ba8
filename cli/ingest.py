"""``prowam ingest``: ROS1 bags, ROS2 bags, MCAP files and HDF5 episode files -> a LeRobot v3.0 dataset.

Usage examples:
    prowam ingest --scaffold episode_000.bag > mapping.toml
    prowam ingest --scaffold episode_0.hdf5 > mapping.toml      # ACT / ALOHA, robomimic / LIBERO
    prowam ingest sample_data/mcap --mapping sample_data/mapping.toml --out runs/sample/dataset
    prowam ingest logs/ --mapping m.toml --out ds --workers 4 --skip-bad
    prowam ingest logs/ --mapping m.toml --out ds --resume      # after an interrupted run
    prowam ingest logs/ --mapping m.toml --out ds --executor local --tasks 8 --workers 4   # datatrove
    prowam ingest /nfs/logs --mapping m.toml --out /nfs/ds --executor slurm --tasks 256 --slurm-partition cpu
    prowam ingest --aggregate --out /nfs/ds     # merge the shards by hand (a rerun converts only what is missing)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from prowam_cli._common import EXIT_OK, EXIT_USAGE, fail
from prowam_data.export import IngestError, IngestOptions, ingest
from prowam_data.export.distributed import EXECUTORS, ExecutorOptions, SubmitReport, aggregate, ingest_distributed
from prowam_data.fsutil import LockedError
from prowam_data.mapping import MappingError, load_mapping
from prowam_data.mapping.scaffold import scaffold_mapping
from prowam_data.readers import ReaderError, open_log

HELP = "ROS1 / ROS2 (sqlite3, mcap) bags, MCAP files and HDF5 episode files -> LeRobot v3.0 dataset"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "ingest",
        help=HELP,
        description=f"{HELP}.\n\n" + __doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "sources",
        nargs="*",
        type=Path,
        metavar="SRC",
        help="log files or directories (directories are searched); each log is one episode, unless the "
        "mapping's [episodes] splits it or it is an HDF5 file of several demos",
    )
    p.add_argument("--mapping", type=Path, metavar="MAPPING.toml", help="topic-to-feature mapping (required)")
    p.add_argument("--out", type=Path, metavar="DATASET_DIR", help="output dataset directory (required)")
    p.add_argument("--repo-id", default="", metavar="NAME", help="dataset repo id (default: local/<out name>)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="episodes (with --executor: tasks) converted at once (default 1; with --executor: every task, "
        "on Slurm no limit)",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted run into the same --out")
    p.add_argument("--skip-bad", action="store_true", help="skip logs that fail and report them")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--scaffold", type=Path, metavar="LOG", help="print a starting mapping for LOG and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group(
        "datatrove (many logs, many machines)",
        "Each of --tasks datatrove tasks converts its share of the logs into one-episode shard\n"
        "datasets; LeRobot's aggregate_datasets then merges them in log order. A rerun of the\n"
        "same command skips finished tasks and finished shards.",
    )
    g.add_argument("--executor", choices=EXECUTORS, help="run the tasks with datatrove's Local/Slurm executor")
    g.add_argument("--tasks", type=int, default=None, metavar="N", help="tasks the logs are split into (default 1)")
    g.add_argument(
        "--aggregate",
        action="store_true",
        help="only merge the finished shards of an --executor run into --out (done automatically after "
        "--executor local and by a dependent job after --executor slurm)",
    )
    g.add_argument(
        "--logging-dir",
        type=Path,
        metavar="DIR",
        help="datatrove logs, completions and stats (default: in the work dir for local, OUT.datatrove for slurm)",
    )
    d = ExecutorOptions()
    g.add_argument("--slurm-partition", default="", metavar="NAME", help="Slurm partition (required for slurm)")
    g.add_argument("--slurm-time", default=d.time, metavar="HH:MM:SS", help=f"time per task (default {d.time})")
    g.add_argument(
        "--slurm-cpus",
        type=int,
        default=d.cpus_per_task,
        metavar="N",
        help=f"CPUs per task (default {d.cpus_per_task})",
    )
    g.add_argument(
        "--slurm-mem-per-cpu",
        type=int,
        default=d.mem_per_cpu_gb,
        metavar="GB",
        help=f"memory per CPU in GB (default {d.mem_per_cpu_gb})",
    )
    g.add_argument("--slurm-qos", default="", metavar="QOS", help="Slurm QOS (default: the cluster's)")
    g.add_argument("--slurm-job-name", default=d.job_name, metavar="NAME", help=f"job name (default {d.job_name})")
    g.add_argument(
        "--slurm-env",
        default="",
        metavar="CMD",
        help="shell line run before each task (default: source this Python's venv activate script)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.scaffold is not None:
        try:
            with open_log(args.scaffold) as reader:
                sys.stdout.write(scaffold_mapping(reader))
        except ReaderError as err:
            return fail(str(err))
        return EXIT_OK
    if args.aggregate:
        return _run_aggregate(args)
    missing = [name for name, v in (("SRC", args.sources), ("--mapping", args.mapping), ("--out", args.out)) if not v]
    if missing:
        print(f"prowam ingest: error: missing {', '.join(missing)} (or use --scaffold LOG)", file=sys.stderr)
        return EXIT_USAGE
    try:
        if args.tasks is not None and args.executor is None:
            raise IngestError(f"--tasks {args.tasks}: needs --executor local or slurm")
        mapping = load_mapping(args.mapping)
        opts = IngestOptions(
            out=args.out,
            repo_id=args.repo_id,
            workers=1 if args.executor or args.workers is None else args.workers,
            resume=args.resume,
            skip_bad=args.skip_bad,
            overwrite=args.overwrite,
            progress=not args.no_progress and sys.stderr.isatty(),
        )
        if args.executor:
            report = ingest_distributed(args.sources, mapping, opts, _executor_options(args))
        else:
            report = ingest(args.sources, mapping, opts)
    except (IngestError, MappingError, LockedError) as err:
        return fail(str(err))
    if isinstance(report, SubmitReport):
        _print_submitted(report)
    else:
        _print_report(report)
    return EXIT_OK


def _executor_options(args: argparse.Namespace) -> ExecutorOptions:
    return ExecutorOptions(
        executor=args.executor,
        tasks=args.tasks or 1,
        workers=-1 if args.workers is None else args.workers,
        logging_dir=args.logging_dir,
        partition=args.slurm_partition,
        time=args.slurm_time,
        cpus_per_task=args.slurm_cpus,
        mem_per_cpu_gb=args.slurm_mem_per_cpu,
        qos=args.slurm_qos,
        job_name=args.slurm_job_name,
        env_command=args.slurm_env,
    )


def _run_aggregate(args: argparse.Namespace) -> int:
    if args.out is None:
        print("prowam ingest: error: --aggregate needs --out DATASET_DIR", file=sys.stderr)
        return EXIT_USAGE
    if args.sources or args.mapping:
        print("prowam ingest: error: --aggregate takes only --out (the plan of the run has the rest)", file=sys.stderr)
        return EXIT_USAGE
    try:
        report = aggregate(args.out)
    except (IngestError, MappingError, LockedError) as err:
        return fail(str(err))
    _print_report(report)
    return EXIT_OK


def _print_submitted(report: SubmitReport) -> None:
    print(
        f"submitted Slurm job {report.job_id}: {report.tasks} tasks over {report.logs} logs, then aggregate job "
        f"{report.aggregate_job_id} -> {report.out}\n"
        f"script: {report.launch_script}\n"
        f"rerun the same command to relaunch unfinished tasks; merge by hand with: "
        f"prowam ingest --aggregate --out {report.out}"
    )


def _print_report(report) -> None:  # noqa: ANN001 - IngestReport
    print(
        f"wrote {report.out}: {len(report.episodes)} episodes, {report.frames} frames in {report.seconds:.1f} s"
        + (f" ({report.resumed} episodes resumed)" if report.resumed else "")
    )
    print(f"{'episode':>7}  {'frames':>6}  {'dropped':>7}  {'worst staleness (ms)':<34}  source")
    for e in report.episodes:
        sync = e["sync"]
        worst = max(sync["worst_staleness_s"].items(), key=lambda kv: kv[1], default=("", 0.0))
        print(
            f"{e['episode_index']:>7}  {e['frames']:>6}  {sync['dropped_frames']:>7}  "
            f"{worst[1] * 1e3:>7.1f} {worst[0]:<26}  {e['source']}"
        )
        for reason, n in sync["dropped"].items():
            print(f"{'':>7}  {'':>6}  {n:>7}  {reason}")
    for s in report.skipped:
        print(f"skipped: {s['error']}")
