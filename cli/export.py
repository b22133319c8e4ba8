"""``prowam export RUN2 --out DIR``: a stage-2 run as a LeRobot ``pretrained_model`` folder.

The folder is what LeRobot's own scripts load for ``--policy.type=prowam`` (the
``lerobot_policy_prowam`` plugin): ``config.json``, ``model.safetensors`` (the frozen SS-DTPE
and the WAM, the run's weights unchanged) and the pre/post-processors with the run's dataset
statistics. Then ``lerobot-eval --policy.path=DIR --env.type=prowam_pickplace`` evaluates it.

Usage examples:
    prowam export runs/sample/wam --out runs/sample/wam_lerobot
    prowam export runs/sample/wam --checkpoint runs/sample/wam/checkpoints/000500 --out wam500
"""

from __future__ import annotations

import argparse
from pathlib import Path

from prowam_cli._common import EXIT_OK, fail

HELP = "a stage-2 run as a LeRobot policy checkpoint (for lerobot-eval)"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help=HELP,
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", type=Path, metavar="RUN2", help="a stage-2 run (prowam train --stage wam)")
    p.add_argument("--out", type=Path, required=True, help="the pretrained_model folder to write")
    p.add_argument("--checkpoint", type=Path, default=None, help="a checkpoint of the run (default its last)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from prowam_model.checkpoint import CheckpointError

    out: Path = args.out
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        return fail(f"{out}: exists and is not empty (pass --overwrite to replace it)")
    try:
        from lerobot_policy_prowam.convert import export_prowam_run
    except ImportError as err:
        return fail(f"the lerobot_policy_prowam plugin is not installed ({err}); run 'bash scripts/setup.sh'")
    try:
        folder = export_prowam_run(args.run_dir, out, args.checkpoint)
    except (CheckpointError, FileNotFoundError) as err:
        return fail(str(err))
    except ValueError as err:  # a run the LeRobot policy cannot represent (its config says which field)
        return fail(f"{args.run_dir}: {err}")
    print(f"wrote {folder} (lerobot-eval --policy.path={folder} --env.type=prowam_pickplace)")
    return EXIT_OK
