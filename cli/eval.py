"""``prowam eval RUN_DIR [DATASET_DIR]``: offline metrics and closed-loop rollouts."""

from __future__ import annotations

import argparse
from pathlib import Path

from prowam_cli._common import not_built_run

HELP = "metrics and plots on held-out episodes; closed-loop rollouts in a gymnasium env"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("eval", help=f"{HELP} [not built yet]", description=HELP)
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("dataset", type=Path, nargs="?", metavar="DATASET_DIR")
    p.add_argument("--stage", choices=("progress", "wam"))
    p.add_argument("--env")
    p.add_argument("--episodes", type=int)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return not_built_run("eval")
