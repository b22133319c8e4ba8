"""The training-loop skeleton both stages use: run directory, resume, schedule, log, checkpoints.

A stage supplies what differs (``step_fn``: one optimisation step returning the values to log;
``save_fn``: its checkpoint) and ``train_loop`` does the rest in the same order for both:

    prepare_run (rank 0) -> resume_from (every rank) -> train_loop:
        for step in [start, end):  step_fn(step)
                                   log row every log_every steps (and the first step)
                                   save_fn(step + 1) every checkpoint_every steps and at the last step
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from prowam_data.fsutil import exclusive_lock
from prowam_model import distributed as dist
from prowam_model.checkpoint import last_checkpoint, load_training_state, load_weights, refuse_non_empty

PRECISIONS = ("fp32", "bf16", "fp64")


@dataclass
class TrainResult:
    run: Path
    steps: int
    losses: list[dict[str, float]]  # every log_every steps
    train_episodes: list[int]
    val_episodes: list[int]
    loop_s: float = 0.0  # wall time of the step loop (checkpoints included, setup not): bench/bench_train.py
    score: float | None = None  # the restart score of the final weights (when asked for)
    restart_scores: dict[int, float] = field(default_factory=dict)  # seed -> score, restarts > 1
    kept_seed: int | None = None  # the candidate kept, restarts > 1


@contextmanager
def training_run(run: Path, device: str | torch.device) -> Iterator[torch.device]:
    """Around one training call: join the torchrun process group (if launched), hold the run folder's
    lock on rank 0 (one trainer per run directory), and yield this process's device."""
    with dist.distributed_run(device), ExitStack() as stack:
        dist.run_on_main(stack.enter_context, exclusive_lock(Path(run)))
        yield dist.device_for(device)


def cosine_schedule(warmup_steps: int, steps: int) -> Callable[[int], float]:
    """The lr factor at a step: linear warm-up over ``warmup_steps``, then cosine decay to 0 at ``steps``."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = (step - warmup_steps) / max(1, steps - warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return factor


def dtype_of(precision: str) -> torch.dtype:
    """The parameter dtype of a ``precision`` (bf16 autocasts the forward; parameters stay fp32)."""
    return torch.float64 if precision == "fp64" else torch.float32


def prepare_run(run: Path, resume: bool, config: dict[str, Any]) -> Path | None:
    """Rank 0: the checkpoint to resume from, after refusing a non-empty run without ``resume``;
    writes ``config.json``."""
    if not resume:
        refuse_non_empty(run)
    ckpt = last_checkpoint(run) if resume else None
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return ckpt


def resume_from(
    ckpt: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LambdaLR
) -> tuple[int, dict[str, Tensor]]:
    """Load a checkpoint's weights, optimizer state and step: (first step to run, the extra tensors saved)."""
    load_weights(model, ckpt)
    loop, extra = load_training_state(ckpt, opt)  # restores the scheduled lr of that step too
    start = int(loop["step"])
    sched.last_epoch = start
    return start, extra


def train_loop(
    *,
    run: Path,
    start: int,
    end: int,
    total: int,
    step_fn: Callable[[int], tuple[Mapping[str, Tensor], Tensor]],
    save_fn: Callable[[int], None],
    sched: torch.optim.lr_scheduler.LambdaLR,
    log_every: int,
    checkpoint_every: int,
    desc: str,
    postfix: Mapping[str, str],
    progress: bool,
) -> tuple[list[dict[str, float]], float]:
    """Steps ``start .. end - 1`` of a ``total``-step run: (the logged rows, wall time of the loop).

    ``step_fn(step)`` runs one step and returns (values to log, gradient norm); the values are
    read (``float``) only on logged steps. ``save_fn(steps_done)`` is called on every rank (a
    stage's checkpoint may need a collective) every ``checkpoint_every`` steps and after the
    last of ``total``. Rank 0 appends each row to ``run/log.jsonl``; ``postfix`` names the
    progress-bar fields (label -> logged key).
    """
    main = dist.is_main()
    losses: list[dict[str, float]] = []
    bar = tqdm(range(start, end), desc=desc, unit="step", disable=not (progress and main), initial=start, total=total)
    loop_start = time.perf_counter()
    with (run / "log.jsonl").open("a") if main else nullcontext() as log:
        for step in bar:
            values, grad_norm = step_fn(step)
            if (step + 1) % log_every == 0 or step == start:
                row = {
                    "step": step + 1,
                    "lr": sched.get_last_lr()[0],
                    "grad_norm": float(grad_norm),
                    **{k: float(v.detach()) for k, v in values.items()},
                }  # the global batch's values, the same on every rank
                losses.append(row)
                if log is not None:
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                bar.set_postfix({label: f"{row[key]:.3f}" for label, key in postfix.items()})
            if (step + 1) % checkpoint_every == 0 or step + 1 == total:
                save_fn(step + 1)
    return losses, time.perf_counter() - loop_start
