"""``prowam label-gates DATASET_DIR``: interaction-anchor weak labels (gate targets)."""

from __future__ import annotations

import argparse
from pathlib import Path

from prowam_cli._common import not_built_run

HELP = "interaction-anchor weak labels (gripper, FK height/speed cues) -> prowam.gate_target"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("label-gates", help=f"{HELP} [not built yet]", description=HELP)
    p.add_argument("dataset", type=Path, metavar="DATASET_DIR")
    p.add_argument("--config", type=Path, help="label TOML with per-task overrides")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return not_built_run("label-gates")
