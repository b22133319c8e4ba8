"""prowam: from ROS logs to a trained, evaluated progress-conditioned World Action Model.

Usage examples:
    prowam ingest --scaffold run.bag > mapping.toml
    prowam ingest sample_data/mcap --mapping sample_data/mapping.toml --out runs/sample/dataset
    prowam inspect runs/sample/dataset
"""

from __future__ import annotations

import os

# Before any import of tqdm: silence the progress bars of LeRobot/datasets internals;
# prowam's own bars pass ``disable=`` explicitly and are not affected.
os.environ.setdefault("TQDM_DISABLE", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from prowam_cli import eval as eval_cmd  # noqa: E402
from prowam_cli import export, ingest, inspect, label_gates, label_prefix, train  # noqa: E402
from prowam_data import __version__  # noqa: E402

COMMANDS = (ingest, label_gates, label_prefix, train, eval_cmd, export, inspect)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="prowam",
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"prowam {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in COMMANDS:
        cmd.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # prowam never downloads at run time
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * args.verbose
    logging.basicConfig(level=max(level, logging.DEBUG), format="%(levelname)s %(name)s: %(message)s")
    if args.verbose == 0:
        for noisy in ("lerobot", "datasets", "huggingface_hub", "libav"):
            logging.getLogger(noisy).setLevel(logging.ERROR)
        import av

        av.logging.set_libav_level(av.logging.ERROR)  # libav's own stderr logger, which LeRobot restores
    try:
        return int(args.run(args))
    except KeyboardInterrupt:
        print("prowam: interrupted", file=sys.stderr)
        return 130


def console() -> None:
    sys.exit(main())


if __name__ == "__main__":
    console()
