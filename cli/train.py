"""``prowam train DATASET_DIR --stage progress|wam --out RUN_DIR``."""

from __future__ import annotations

import argparse
from pathlib import Path

from prowam_cli._common import not_built_run

HELP = "train stage 1 (SS-DTPE progress encoder) or stage 2 (joint WAM with HPIM)"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help=f"{HELP} [not built yet]", description=HELP)
    p.add_argument("dataset", type=Path, metavar="DATASET_DIR")
    p.add_argument("--stage", choices=("progress", "wam"), required=True)
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR")
    p.add_argument("--config", type=Path)
    p.add_argument("--progress", type=Path, metavar="STAGE1_RUN_DIR")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return not_built_run("train")
