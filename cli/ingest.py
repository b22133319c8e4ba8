"""``prowam ingest``: ROS1 bags, ROS2 bags and MCAP files -> a LeRobot v3.0 dataset.

Usage examples:
    prowam ingest --scaffold episode_000.bag > mapping.toml
    prowam ingest sample_data/mcap --mapping sample_data/mapping.toml --out runs/sample/dataset
    prowam ingest logs/ --mapping m.toml --out ds --workers 4 --skip-bad
    prowam ingest logs/ --mapping m.toml --out ds --resume      # after an interrupted run
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from prowam_cli._common import EXIT_OK, EXIT_USAGE, fail
from prowam_data.export import IngestError, IngestOptions, ingest
from prowam_data.fsutil import LockedError
from prowam_data.mapping import MappingError, load_mapping
from prowam_data.mapping.scaffold import scaffold_mapping
from prowam_data.readers import ReaderError, open_log

HELP = "ROS1 / ROS2 (sqlite3, mcap) bags and MCAP files -> LeRobot v3.0 dataset"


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
        help="log files or directories (each log is one episode; directories are searched)",
    )
    p.add_argument("--mapping", type=Path, metavar="MAPPING.toml", help="topic-to-feature mapping (required)")
    p.add_argument("--out", type=Path, metavar="DATASET_DIR", help="output dataset directory (required)")
    p.add_argument("--repo-id", default="", metavar="NAME", help="dataset repo id (default: local/<out name>)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="episodes converted in parallel (default 1)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run into the same --out")
    p.add_argument("--skip-bad", action="store_true", help="skip logs that fail and report them")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--scaffold", type=Path, metavar="LOG", help="print a starting mapping for LOG and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.scaffold is not None:
        try:
            with open_log(args.scaffold) as reader:
                sys.stdout.write(scaffold_mapping(reader))
        except ReaderError as err:
            return fail(str(err))
        return EXIT_OK
    missing = [name for name, v in (("SRC", args.sources), ("--mapping", args.mapping), ("--out", args.out)) if not v]
    if missing:
        print(f"prowam ingest: error: missing {', '.join(missing)} (or use --scaffold LOG)", file=sys.stderr)
        return EXIT_USAGE
    try:
        mapping = load_mapping(args.mapping)
        opts = IngestOptions(
            out=args.out,
            repo_id=args.repo_id,
            workers=args.workers,
            resume=args.resume,
            skip_bad=args.skip_bad,
            overwrite=args.overwrite,
            progress=not args.no_progress and sys.stderr.isatty(),
        )
        report = ingest(args.sources, mapping, opts)
    except (IngestError, MappingError, LockedError) as err:
        return fail(str(err))
    _print_report(report)
    return EXIT_OK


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
