"""Training of the ``autoencoder`` latent (``prowam_model.latents.ConvAutoencoder``) before stage 2.

The autoencoder is fitted to the training split's frames only (reconstruction MSE, AdamW with a
cosine decay), its latent channels are then standardised over those frames, and it is frozen:
stage 2 never updates it. Same input and seed, same weights (the initialisation draws from a
forked RNG, so the WAM's own initialisation does not depend on whether an autoencoder was
trained first). The trained autoencoder is saved in the stage-2 run (``autoencoder/``), so an
interrupted run resumes without retraining it, and is part of every stage-2 checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from prowam_model.latents import AutoencoderConfig, ConvAutoencoder

logger = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
LOG = "log.jsonl"


def train_autoencoder(
    frames: torch.Tensor,
    cfg: AutoencoderConfig,
    image_size: tuple[int, int],
    progress: bool = False,
    log_every: int = 50,
) -> tuple[ConvAutoencoder, list[dict[str, float]]]:
    """Fit a ConvAutoencoder to ``frames`` (uint8 (N, 3, H, W)); returns it frozen, with its loss curve."""
    from tqdm import tqdm

    if frames.ndim != 4 or frames.shape[1] != 3 or tuple(frames.shape[-2:]) != tuple(image_size):
        raise ValueError(
            f"autoencoder frames must be (N, 3, {image_size[0]}, {image_size[1]}), got {tuple(frames.shape)}"
        )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = ConvAutoencoder(cfg, image_size)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warmup = min(50, cfg.steps // 10)

    def lr_factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(1, cfg.steps - warmup)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    rng = np.random.default_rng([cfg.seed, 7])
    losses: list[dict[str, float]] = []
    model.train()
    bar = tqdm(range(cfg.steps), desc="Training autoencoder", unit="step", disable=not progress)
    for step in bar:
        idx = torch.from_numpy(rng.integers(0, frames.shape[0], size=cfg.batch_size))
        x = frames[idx].float() / 255.0  # (B, 3, H, W)
        loss = F.mse_loss(model.decode_cells(model.encode_cells(x)), x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % log_every == 0 or step == 0:
            losses.append({"step": step + 1, "mse": float(loss.detach()), "lr": sched.get_last_lr()[0]})
            bar.set_postfix(mse=f"{losses[-1]['mse']:.5f}")
    model.eval()
    mean, std = cell_statistics(model, frames)
    model.set_standardisation(mean, std)
    logger.info("autoencoder: %d steps, final mse %.5f", cfg.steps, losses[-1]["mse"])
    return model.freeze(), losses


@torch.no_grad()
def cell_statistics(
    model: ConvAutoencoder, frames: torch.Tensor, batch: int = 256
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std (C_z,) of the raw latent cells over ``frames``."""
    total = torch.zeros(model.cfg.latent_channels, dtype=torch.float64)
    sq = torch.zeros_like(total)
    count = 0
    for start in range(0, frames.shape[0], batch):
        cells = model.encode_cells(frames[start : start + batch].float() / 255.0).double()  # (N, C_z, h, w)
        total += cells.sum(dim=(0, 2, 3))
        sq += (cells**2).sum(dim=(0, 2, 3))
        count += cells.shape[0] * cells.shape[2] * cells.shape[3]
    mean = total / count
    std = (sq / count - mean**2).clamp(min=0.0).sqrt()
    return mean.float(), std.float()


@torch.no_grad()
def reconstruction_mse(model: ConvAutoencoder, frames: torch.Tensor, batch: int = 256) -> float:
    """Mean squared reconstruction error of ``frames`` (uint8 (N, 3, H, W)) through the tokens."""
    err, n = 0.0, 0
    for start in range(0, frames.shape[0], batch):
        x = frames[start : start + batch].float() / 255.0
        rec = model.decode(model.encode(x[:, None]))[:, 0]
        err += float(((rec - x) ** 2).sum())
        n += x.numel()
    return err / n


def save_autoencoder(
    folder: Path, model: ConvAutoencoder, losses: list[dict[str, float]], extra: dict[str, Any]
) -> None:
    """``folder``/model.safetensors + config.json + log.jsonl (written last: its presence marks a finished one)."""
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(folder / WEIGHTS))
    with (folder / LOG).open("w") as log:
        for row in losses:
            log.write(json.dumps(row) + "\n")
    config = {"autoencoder": dataclasses.asdict(model.cfg), "image_size": list(model.image_size), **extra}
    (folder / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")


def load_autoencoder(folder: Path, cfg: AutoencoderConfig, image_size: tuple[int, int]) -> ConvAutoencoder | None:
    """The autoencoder saved in ``folder`` if it was trained with ``cfg`` at ``image_size``, else None."""
    if not (folder / CONFIG).is_file():
        return None
    saved = json.loads((folder / CONFIG).read_text())
    if saved.get("autoencoder") != dataclasses.asdict(cfg) or list(saved.get("image_size", [])) != list(image_size):
        logger.info("%s: saved autoencoder has another config; training a new one", folder)
        return None
    model = ConvAutoencoder(cfg, image_size)
    model.load_state_dict(load_file(str(folder / WEIGHTS)))
    return model.freeze()
