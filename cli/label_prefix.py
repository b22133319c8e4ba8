"""``prowam label-prefix DATASET_DIR``: instruction-prefix soft targets for semantic progress.

Writes prowam.progress_time (r_t = t / (T - 1)), prowam.prefix_target (the Gaussian
soft target over the M instruction-prefix positions, padded to the dataset's
largest M) and prowam.prefix_mask; the tokens of every task are stored once in
meta/prowam.json.

Usage examples:
    prowam label-prefix runs/sample/dataset
    prowam label-prefix ds --sigma 2.0 --tokenizer words
    prowam label-prefix big_dataset --workers 4
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from prowam_cli._common import EXIT_OK, fail
from prowam_data.dataset import DatasetError
from prowam_data.fsutil import LockedError
from prowam_data.labels import PrefixConfig, label_prefix

HELP = "instruction-prefix soft targets for semantic progress alignment"
# prowam_model.text.DEFAULT_TOKENIZER, spelled out: importing that module loads torch, which
# every prowam command (and every spawned worker, which imports this CLI again) would pay
DEFAULT_TOKENIZER = "minilm"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "label-prefix",
        help=HELP,
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", type=Path, metavar="DATASET_DIR")
    p.add_argument(
        "--sigma",
        type=float,
        default=PrefixConfig().sigma,
        help=f"width of the Gaussian soft target, in prefix positions (default {PrefixConfig().sigma})",
    )
    p.add_argument(
        "--tokenizer",
        default=DEFAULT_TOKENIZER,
        help="'minilm' (default, offline all-MiniLM-L6-v2), 'words', or a folder with tokenizer.json",
    )
    p.add_argument(
        "--workers", type=int, default=1, metavar="N", help="episodes computed in parallel (default 1; same targets)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from prowam_model.text import TextError, load_tokenizer

    try:
        cfg = PrefixConfig(sigma=args.sigma)
        tok = load_tokenizer(args.tokenizer)
        report = label_prefix(args.dataset, tok.tokens, dataclasses.asdict(tok.info), cfg, workers=args.workers)
    except (DatasetError, TextError, LockedError) as err:
        return fail(str(err))
    except ValueError as err:
        return fail(f"{args.dataset}: {err}")
    print(
        f"labeled {args.dataset}: {report.episodes} episodes, {report.frames} frames, "
        f"prefix width M_max = {report.width} ({tok.info.name} tokenizer)"
    )
    for task, tokens in report.tokens.items():
        print(f"  M = {len(tokens):>3}  {task}")
    return EXIT_OK
