"""``prowam inspect PATH``: topics of a log, or episodes/features/tasks/labels of a dataset.

Usage examples:
    prowam inspect sample_data/ros1/episode_000.bag
    prowam inspect runs/sample/dataset --json
    prowam inspect episode_0.hdf5          # ACT / ALOHA or robomimic / LIBERO HDF5 file
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from prowam_cli._common import EXIT_OK, fail
from prowam_data.dataset import DatasetError
from prowam_data.inspect import InspectError, summarize
from prowam_data.readers import ReaderError

HELP = "show what a log (topics, types, counts, rates) or a dataset (episodes, features, labels) holds"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("inspect", help=HELP, description=HELP)
    p.add_argument(
        "path",
        type=Path,
        metavar="PATH",
        help="a log file, a ROS2 bag directory, an HDF5 episode file or a dataset directory",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    try:
        summary = summarize(args.path)
    except (InspectError, ReaderError, DatasetError) as err:
        return fail(str(err))
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True, default=str))
    elif summary["kind"] == "log":
        _print_log(summary)
    else:
        _print_dataset(summary)
    return EXIT_OK


def _print_log(s: dict[str, Any]) -> None:
    print(f"{s['path']}: {s['format']}, {s['messages']} messages, {s['duration_s']:.3f} s")
    width = max([len(t["name"]) for t in s["topics"]] + [5])
    twidth = max([len(t["type"]) for t in s["topics"]] + [4])
    print(f"  {'topic':<{width}}  {'type':<{twidth}}  {'count':>7}  {'rate Hz':>8}  {'span s':>8}")
    for t in s["topics"]:
        flag = "" if t["supported"] else "  (not mappable)"
        print(
            f"  {t['name']:<{width}}  {t['type']:<{twidth}}  {t['count']:>7}  {t['rate_hz']:>8.2f}  "
            f"{t['duration_s']:>8.3f}{flag}"
        )
    for k, v in sorted(s["metadata"].items()):
        print(f"  metadata {k} = {v}")


def _print_dataset(s: dict[str, Any]) -> None:
    lengths = s["episode_lengths"]
    print(f"{s['path']}: LeRobot {s['codebase_version']} dataset {s['repo_id']}, robot {s['robot_type'] or '-'}")
    print(
        f"  {s['episodes']} episodes, {s['frames']} frames at {s['fps']} fps"
        + (f" (episode length {min(lengths)}-{max(lengths)})" if lengths else "")
    )
    print("  features:")
    for k, v in s["features"].items():
        print(f"    {k:<36} {v['dtype']:<8} {tuple(v['shape'])}")
    print("  tasks:")
    for t in s["tasks"]:
        print(f"    {t}")
    print(f"  prowam labels: {', '.join(s['prowam_labels']) or 'none'}")
