"""``prowam eval RUN_DIR [DATASET_DIR]``: metrics and plots on held-out episodes.

``--stage progress`` (a stage-1 run): Spearman (VOC) and Kendall correlation of the
predicted semantic completion with time, backward steps, error against mu_t;
metrics.json and PNGs in RUN_DIR/eval_progress (or --out). The WAM metrics and
closed-loop rollouts (``--stage wam``, ``--env``) are not built yet.

Usage examples:
    prowam eval runs/sample/progress runs/sample/dataset --stage progress
"""

from __future__ import annotations

import argparse
from pathlib import Path

from prowam_cli._common import EXIT_OK, fail, not_built_run

HELP = "metrics and plots on held-out episodes; closed-loop rollouts in a gymnasium env"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval", help=HELP, description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("dataset", type=Path, nargs="?", metavar="DATASET_DIR", help="default: the run's dataset")
    p.add_argument("--stage", choices=("progress", "wam"), default="progress")
    p.add_argument("--out", type=Path, help="output folder (default RUN_DIR/eval_<stage>)")
    p.add_argument("--checkpoint", type=Path, help="a checkpoint folder (default RUN_DIR/checkpoints/last)")
    p.add_argument("--episodes", type=str, help="comma-separated episode indices (default: the held-out split)")
    p.add_argument("--env", help="closed-loop rollouts in this gymnasium env (not built yet)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.stage == "wam" or args.env:
        return not_built_run("eval --stage wam / --env")
    from prowam_data.labels import DatasetError
    from prowam_model.checkpoint import CheckpointError
    from prowam_model.data import DataError
    from prowam_model.eval_progress import evaluate_progress
    from prowam_model.text import TextError

    try:
        episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
        metrics = evaluate_progress(args.run_dir, args.dataset, args.out, episodes, args.checkpoint)
    except (CheckpointError, DataError, DatasetError, TextError) as err:
        return fail(str(err))
    except ValueError as err:
        return fail(f"{args.run_dir}: {err}")
    print(f"progress on held-out episodes {metrics['episodes']} ({metrics['checkpoint']})")
    print(f"{'episode':>7}  {'frames':>6}  {'spearman':>8}  {'kendall':>7}  {'backward':>8}  {'|s-mu|':>6}")
    for ep, m in metrics["per_episode"].items():
        print(
            f"{ep:>7}  {m['frames']:>6}  {m['spearman']:>8.3f}  {m['kendall']:>7.3f}  {m['backward_fraction']:>8.3f}"
            f"  {m['mae_vs_mu']:>6.2f}"
        )
    o = metrics["overall"]
    print(
        f"{'overall':>7}  {'':>6}  {o['spearman']:>8.3f}  {o['kendall']:>7.3f}  {o['backward_fraction']:>8.3f}"
        f"  {o['mae_vs_mu']:>6.2f}"
    )
    out = args.out or args.run_dir / "eval_progress"
    print(f"wrote {out / 'metrics.json'} and plots")
    return EXIT_OK
