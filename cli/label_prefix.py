"""``prowam label-prefix DATASET_DIR``: instruction-prefix soft targets."""

from __future__ import annotations

import argparse
from pathlib import Path

from prowam_cli._common import not_built_run

HELP = "instruction-prefix soft targets for semantic progress alignment"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("label-prefix", help=f"{HELP} [not built yet]", description=HELP)
    p.add_argument("dataset", type=Path, metavar="DATASET_DIR")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return not_built_run("label-prefix")
