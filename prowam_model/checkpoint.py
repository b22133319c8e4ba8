"""Checkpoints: safetensors weights + JSON config + optimizer, RNG and loop state (never pickle).

Layout (as LeRobot's ``save_checkpoint``)::

    RUN/checkpoints/000300/pretrained_model/{model.safetensors, config.json}
    RUN/checkpoints/000300/training_state/{optimizer_state.safetensors, optimizer_param_groups.json,
                                           rng_state.safetensors, extra.safetensors, training_step.json}
    RUN/checkpoints/last -> 000300

A checkpoint is written to ``000300.tmp`` and renamed, and ``last`` is replaced
atomically, so a kill never leaves a half-written checkpoint behind ``last``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read (missing file, pickle, wrong shapes)."""


def checkpoint_dir(run: Path, step: int) -> Path:
    return Path(run) / "checkpoints" / f"{step:06d}"


def save_checkpoint(
    run: Path,
    step: int,
    model: torch.nn.Module,
    config: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    extra: dict[str, torch.Tensor],
    loop_state: dict[str, Any],
) -> Path:
    from lerobot.optim.optimizers import save_optimizer_state
    from lerobot.utils.random_utils import save_rng_state

    final = checkpoint_dir(run, step)
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "pretrained_model").mkdir(parents=True)
    (tmp / "training_state").mkdir()
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, tmp / "pretrained_model" / MODEL_FILE)
    (tmp / "pretrained_model" / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    save_optimizer_state(optimizer, tmp / "training_state")
    save_rng_state(tmp / "training_state")
    save_file({k: v.detach().contiguous() for k, v in extra.items()}, tmp / "training_state" / "extra.safetensors")
    (tmp / "training_state" / "training_step.json").write_text(
        json.dumps({"step": step, **loop_state}, indent=2) + "\n"
    )
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    link = final.parent / "last"
    tmp_link = final.parent / "last.tmp"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(final.name)
    os.replace(tmp_link, link)
    return final


def refuse_non_empty(run: Path) -> None:
    """A run started without ``--resume`` must not write into a run directory that holds anything."""
    if run.exists() and any(run.iterdir()):
        raise FileExistsError(f"{run}: run directory is not empty; pass --resume to continue it")


def last_checkpoint(run: Path) -> Path | None:
    link = Path(run) / "checkpoints" / "last"
    return link.resolve() if link.exists() else None


def open_checkpoint(
    run: Path, checkpoint: Path | None, stage: str, required: tuple[str, ...]
) -> tuple[Path, dict[str, Any], dict[str, torch.Tensor]]:
    """A run's checkpoint (``checkpoint`` or ``run/checkpoints/last``) of ``stage``: (path, config, weights).

    Refuses a missing checkpoint, another stage's, a pickle (before anything else is read
    into a model) and a config.json without the ``required`` keys, each with one line.
    """
    names = {"progress": "progress (stage 1)", "wam": "wam (stage 2)"}
    ckpt = Path(checkpoint) if checkpoint else last_checkpoint(Path(run))
    if ckpt is None:
        raise CheckpointError(f"{run}: no checkpoint (checkpoints/last missing); train first")
    config = read_config(ckpt)
    if config.get("stage") != stage:
        raise CheckpointError(f"{ckpt}: a {config.get('stage')!r} checkpoint, not a {names.get(stage, stage)} one")
    weights = read_weights(ckpt)
    missing = [k for k in required if k not in config]
    if missing:
        raise CheckpointError(f"{ckpt}: config.json lacks {', '.join(missing)}")
    return ckpt, config, weights


def read_config(path: Path) -> dict[str, Any]:
    """config.json of a checkpoint (``path`` is the checkpoint or its pretrained_model folder)."""
    f = _pretrained(path) / CONFIG_FILE
    try:
        return json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{f}: unreadable checkpoint config ({err})") from err


def _pretrained(path: Path) -> Path:
    path = Path(path)
    return path / "pretrained_model" if (path / "pretrained_model").is_dir() else path


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    """The safetensors weights of a checkpoint; pickles and corrupt files are refused."""
    f = _pretrained(path) / MODEL_FILE
    if not f.is_file():
        pickles = sorted(p.name for p in _pretrained(path).glob("*") if p.suffix in (".pt", ".pth", ".bin", ".pkl"))
        found = f" (found {', '.join(pickles)}: pickled checkpoints are never loaded)" if pickles else ""
        raise CheckpointError(f"{f}: no safetensors weights{found}")
    try:
        return load_file(f)
    except Exception as err:  # safetensors raises its own error types on corrupt files
        raise CheckpointError(f"{f}: not a safetensors file ({type(err).__name__}: {err})") from err


def load_weights(model: torch.nn.Module, path: Path, state: dict[str, torch.Tensor] | None = None) -> None:
    """Load safetensors weights into ``model`` (strict: names and shapes must match)."""
    f = _pretrained(path) / MODEL_FILE
    state = read_weights(path) if state is None else state
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches
        raise CheckpointError(f"{f}: weights do not fit the model ({str(err).splitlines()[-1].strip()})") from err
    if missing or unexpected:
        raise CheckpointError(f"{f}: weights do not fit the model (missing {missing[:3]}, unexpected {unexpected[:3]})")


def load_training_state(ckpt: Path, optimizer: torch.optim.Optimizer) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Restore optimizer and RNG state; returns (loop state incl. "step", extra tensors)."""
    from lerobot.optim.optimizers import load_optimizer_state
    from lerobot.utils.random_utils import load_rng_state

    ts = Path(ckpt) / "training_state"
    load_optimizer_state(optimizer, ts)
    load_rng_state(ts)
    extra = load_file(ts / "extra.safetensors")
    return json.loads((ts / "training_step.json").read_text()), extra


LEROBOT_POLICY_TYPE = "prowam"  # the ``type`` of a LeRobot prowam policy config


def lerobot_prowam_folder(path: Path) -> Path | None:
    """The ``pretrained_model`` folder of a LeRobot prowam checkpoint at or under ``path``, else None."""
    path = Path(path)
    for folder in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        config = folder / "config.json"
        if not config.is_file():
            continue
        try:
            kind = json.loads(config.read_text()).get("type")
        except (OSError, json.JSONDecodeError, AttributeError):
            return None
        return folder.resolve() if kind == LEROBOT_POLICY_TYPE else None
    return None
