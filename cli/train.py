"""``prowam train DATASET_DIR --stage progress|wam --out RUN_DIR``.

Stage 1 (``--stage progress``) trains the SS-DTPE progress encoder alone on a dataset
with prefix targets (``prowam label-prefix``). Stage 2 (``--stage wam --progress RUN1``) trains the
joint WAM with HPIM on the frozen SS-DTPE of a stage-1 run (gate labels from ``prowam label-gates``).

Several processes train one run under torchrun (gloo on CPU, nccl with --device cuda,
one GPU per process); the result equals one process with the same batch_size, which
must be a multiple of the process count. Rank 0 writes the run directory.

Usage examples:
    prowam train runs/sample/dataset --stage progress --out runs/sample/progress
    prowam train ds --stage progress --out run --config configs/progress_paper.toml --device cuda
    prowam train ds --stage progress --out run --resume          # after an interruption
    prowam train runs/sample/dataset --stage wam --progress runs/sample/progress --out runs/sample/wam
    prowam train ds --stage wam --progress run1 --out run2 --config configs/wam_cpu.toml
    torchrun --standalone --nproc_per_node 2 -m prowam_cli train ds --stage progress --out run
    torchrun --standalone --nproc_per_node 8 -m prowam_cli train ds --stage progress --out run \
        --config configs/progress_paper.toml --device cuda --precision bf16 --compile
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from prowam_cli._common import EXIT_OK, fail

HELP = "train stage 1 (SS-DTPE progress encoder) or stage 2 (joint WAM with HPIM)"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help=HELP,
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", type=Path, metavar="DATASET_DIR")
    p.add_argument("--stage", choices=("progress", "wam"), required=True)
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR")
    p.add_argument(
        "--config",
        type=Path,
        help="stage 1: TOML with [model] (preset = cpu|paper, SSDTPEConfig fields) and [train]; "
        "stage 2: [model] (WAMConfig fields), [model.hpim], [model.flow], [train] (configs/wam_cpu.toml)",
    )
    p.add_argument("--progress", type=Path, metavar="STAGE1_RUN_DIR", help="stage 2: the frozen SS-DTPE run")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoints/last")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--steps", type=int, help="override [train] steps")
    p.add_argument(
        "--precision",
        choices=("fp32", "bf16", "fp64"),
        help="override [train] precision: bf16 autocasts the forward (for GPUs; allowed but slow on CPU), "
        "fp64 is for exactness checks",
    )
    p.add_argument(
        "--compile", action="store_true", default=None, help="torch.compile the model ([train] compile; for GPUs)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from prowam_data.dataset import DatasetError
    from prowam_data.fsutil import LockedError
    from prowam_model.checkpoint import CheckpointError
    from prowam_model.distributed import DistributedError, is_main
    from prowam_model.episodes import DataError
    from prowam_model.progress.train import TrainConfigError
    from prowam_model.text import TextError
    from prowam_model.wam.train import WAMTrainConfigError

    if args.stage == "wam" and args.progress is None:
        return fail("train --stage wam needs --progress STAGE1_RUN_DIR (a run of `prowam train --stage progress`)")
    errors = (TrainConfigError, WAMTrainConfigError, DataError, DatasetError, TextError, CheckpointError)
    try:
        result, parts = _train_wam(args) if args.stage == "wam" else _train_progress(args)
    except (*errors, FileExistsError, LockedError, DistributedError) as err:
        return fail(str(err))
    except ValueError as err:
        return fail(f"{args.config or 'config'}: {err}")
    if not is_main():  # under torchrun rank 0 alone reports
        return EXIT_OK
    first, last = result.losses[0], result.losses[-1]
    detail = ", ".join(f"{k} {first[k]:.4f} -> {last[k]:.4f}" for k in parts if k in last)
    print(f"trained {result.run}: {result.steps} steps; loss {first['total']:.4f} -> {last['total']:.4f} ({detail})")
    if result.kept_seed is not None:
        scores = ", ".join(f"seed {seed} {score:.4f}" for seed, score in sorted(result.restart_scores.items()))
        print(f"kept restart seed {result.kept_seed} (training objective on the scoring windows: {scores})")
    print(
        f"train episodes {result.train_episodes}, held out {result.val_episodes}; "
        f"checkpoint {result.run / 'checkpoints' / 'last'}"
    )
    return EXIT_OK


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    """[train] values given on the command line."""
    given = {"steps": args.steps, "precision": args.precision, "compile": args.compile}
    return {k: v for k, v in given.items() if v is not None}


def _train_progress(args: argparse.Namespace) -> tuple[Any, tuple[str, ...]]:
    """Stage 1: SS-DTPE alone."""
    from prowam_model.progress.train import load_config, train_progress

    model_cfg, train_cfg = load_config(args.config)
    train_cfg = dataclasses.replace(train_cfg, **_overrides(args))
    result = train_progress(args.dataset, args.out, model_cfg, train_cfg, device=args.device, resume=args.resume,
                            progress=sys.stderr.isatty())  # fmt: skip
    return result, ("sem", "temp")


def _train_wam(args: argparse.Namespace) -> tuple[Any, tuple[str, ...]]:
    """Stage 2: the joint WAM with HPIM on the frozen SS-DTPE of ``--progress``."""
    from prowam_model.wam.train import load_wam_config, train_wam

    model_cfg, train_cfg = load_wam_config(args.config)
    train_cfg = dataclasses.replace(train_cfg, **_overrides(args))
    result = train_wam(args.dataset, args.out, args.progress, model_cfg, train_cfg, device=args.device,
                       resume=args.resume, progress=sys.stderr.isatty())  # fmt: skip
    return result, ("act", "vid", "gate")
