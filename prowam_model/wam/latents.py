"""Frozen video-latent encoders of the small WAM backbone (the paper's frozen Wan2.2 VAE, scaled down).

The WAM never trains its latent encoder: it reads O_t and predicts its futures in the latent
space of a frozen ``LatentEncoder`` (frames (B, T, 3, H, W) in [0, 1] -> tokens (B, T, S, C)).
Two are built in (``WAMConfig.latent``):

- ``autoencoder`` (default): :class:`ConvAutoencoder`, a small convolutional autoencoder trained
  on the training split's frames before stage 2 (``train_autoencoder``, below), then frozen and
  saved in the run. Its latent is a grid of cells (``latent_channels`` values each, one cell per
  ``downsample`` x ``downsample`` pixels), standardised per channel over the training frames, and
  cut into tokens of ``token_patch`` x ``token_patch`` cells, as a DiT patchifies VAE latents::

      frame (3, H, W) --conv s2 x log2(downsample)--> cells (C_z, H/ds, W/ds) --standardise-->
          --patchify p x p--> tokens ((H/ds/p) (W/ds/p), C_z p^2)

  The decoder mirrors the encoder (convolutions and stride-2 transposed convolutions); it is used
  only to train the encoder and to look at predicted futures.
- ``pooled_pixels``: :class:`PooledPixelLatents`, parameter-free average pooling cut into
  patches. Too coarse to place a grasp on the sample task (a linear probe from its tokens to the
  cube position does no better than the mean; ``scripts/latent_probe.py``).

Fitting the autoencoder (``train_autoencoder``): reconstruction MSE on the training split's frames
only, AdamW with a cosine decay; its latent channels are then standardised over those frames and
it is frozen: stage 2 never updates it. Same input and seed, same weights (the initialisation
draws from a forked RNG, so the WAM's own initialisation does not depend on whether an autoencoder
was trained first). It is saved in the stage-2 run (``autoencoder/``), so an interrupted run
resumes without retraining it, and is part of every stage-2 checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

LATENTS = ("autoencoder", "pooled_pixels")


class LatentEncoder(Protocol):
    """A frozen video-latent encoder: frames (B, T, 3, H, W) in [0, 1] -> latents (B, T, S, C)."""

    tokens_per_frame: int
    channels: int
    token_grid: tuple[int, int]  # (rows, columns) of a frame's tokens, row-major
    cell_channels: int  # values per cell of the grid the tokens are cut from

    def encode(self, frames: Tensor) -> Tensor: ...

    def token_cells(self, tokens: Tensor) -> Tensor:
        """Tokens (N, S, C) of one frame each -> the grid of cells they were cut from (N, cell_channels, h, w)."""
        ...


def sincos_2d(rows: int, cols: int, dim: int) -> Tensor:
    """Fixed 2D sine-cosine position embeddings (DiT's, MAE's) of a rows x cols token grid: (rows cols, dim).

    Half the channels encode the row, half the column, each with sin and cos at dim / 4 frequencies.
    """
    if dim % 4:
        raise ValueError(f"sincos_2d needs dim divisible by 4, got {dim}")
    freqs = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4))  # (dim/4,)
    r, c = torch.meshgrid(
        torch.arange(rows, dtype=torch.float64), torch.arange(cols, dtype=torch.float64), indexing="ij"
    )
    parts = []
    for pos in (r.reshape(-1), c.reshape(-1)):
        args = pos[:, None] * freqs[None]  # (S, dim/4)
        parts += [torch.sin(args), torch.cos(args)]
    return torch.cat(parts, dim=1).float()  # (S, dim)


class PooledPixelLatents:
    """Parameter-free latents: average-pool to res x res, cut into p x p patches, centre to [-1, 1].

    (B, T, 3, H, W) -> (B, T, (res/p)^2, 3 p^2). Nothing is learned, so nothing can drift or be random.
    """

    def __init__(self, resolution: int, patch: int) -> None:
        self.resolution = resolution
        self.patch = patch
        self.tokens_per_frame = (resolution // patch) ** 2
        self.channels = 3 * patch * patch
        self.token_grid = (resolution // patch, resolution // patch)
        self.cell_channels = 3

    def encode(self, frames: Tensor) -> Tensor:
        b, t, c, h, w = frames.shape
        x = F.adaptive_avg_pool2d(frames.reshape(b * t, c, h, w), self.resolution)  # (BT, 3, res, res)
        p, g = self.patch, self.resolution // self.patch
        x = x.reshape(b * t, c, g, p, g, p).permute(0, 2, 4, 1, 3, 5)  # (BT, g, g, 3, p, p)
        return (x.reshape(b, t, g * g, c * p * p) - 0.5) * 2.0  # (B, T, S, C)

    def token_cells(self, tokens: Tensor) -> Tensor:
        n, p, g = tokens.shape[0], self.patch, self.resolution // self.patch
        x = tokens.reshape(n, g, g, 3, p, p).permute(0, 3, 1, 4, 2, 5)  # (N, 3, g, p, g, p)
        return x.reshape(n, 3, self.resolution, self.resolution)


@dataclass
class AutoencoderConfig:
    """The autoencoder latent: architecture and its own training (before stage 2, on training frames only)."""

    width: int = 32  # channels of the first level (doubled once, at the second level)
    latent_channels: int = 8  # C_z, values per latent cell
    downsample: int = 4  # pixels per latent cell side (a power of 2: one stride-2 level per factor 2)
    token_patch: int = 4  # latent cells per token side (the DiT patch size) -> C = C_z p^2 values per token
    steps: int = 1500  # optimizer steps of the autoencoder's training
    batch_size: int = 32  # frames per step
    lr: float = 2e-3  # AdamW learning rate, cosine decay to 0
    weight_decay: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("width", "latent_channels", "downsample", "token_patch", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"autoencoder.{name} must be >= 1, got {getattr(self, name)}")
        if self.downsample < 2 or self.downsample & (self.downsample - 1):
            raise ValueError(f"autoencoder.downsample must be a power of 2 >= 2, got {self.downsample}")
        if not self.lr > 0:
            raise ValueError(f"autoencoder.lr must be > 0, got {self.lr}")

    @property
    def levels(self) -> int:
        return int(math.log2(self.downsample))

    def cells(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """Latent grid (h, w) of an image, after checking that cells and tokens tile it."""
        h, w = image_size
        cell = self.downsample * self.token_patch
        if h % cell or w % cell:
            raise ValueError(
                f"image_size {tuple(image_size)} must be divisible by autoencoder.downsample x token_patch "
                f"= {self.downsample} x {self.token_patch} = {cell}"
            )
        return h // self.downsample, w // self.downsample


class ConvAutoencoder(nn.Module):
    """The ``autoencoder`` latent; frozen once trained (``freeze``): a ``LatentEncoder`` as a module.

    ``latent_mean``/``latent_std`` (buffers, saved with the weights) standardise each latent
    channel over the training frames, so that flow matching sees unit-scale targets.
    """

    def __init__(self, cfg: AutoencoderConfig, image_size: tuple[int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.grid = cfg.cells(self.image_size)  # (h, w) cells
        p = cfg.token_patch
        self.token_grid = (self.grid[0] // p, self.grid[1] // p)
        self.tokens_per_frame = self.token_grid[0] * self.token_grid[1]
        self.channels = cfg.latent_channels * p * p
        self.cell_channels = cfg.latent_channels
        widths = [cfg.width * min(2**i, 2) for i in range(cfg.levels)]  # per level, e.g. 32, 64
        enc: list[nn.Module] = []
        ch = 3
        for w in widths:  # (ch, H, W) -> (w, H/2, W/2)
            enc += [nn.Conv2d(ch, w, 4, stride=2, padding=1), nn.SiLU(), nn.Conv2d(w, w, 3, padding=1), nn.SiLU()]
            ch = w
        enc.append(nn.Conv2d(ch, cfg.latent_channels, 1))
        self.encoder = nn.Sequential(*enc)
        dec: list[nn.Module] = [nn.Conv2d(cfg.latent_channels, ch, 3, padding=1), nn.SiLU()]
        for i in range(len(widths)):  # mirror: (ch, h, w) -> (next, 2h, 2w)
            nxt = widths[-i - 2] if i + 1 < len(widths) else 3
            dec += [nn.Conv2d(ch, ch, 3, padding=1), nn.SiLU(), nn.ConvTranspose2d(ch, nxt, 4, stride=2, padding=1)]
            if nxt != 3:
                dec.append(nn.SiLU())
            ch = nxt
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_channels))
        self.register_buffer("latent_std", torch.ones(cfg.latent_channels))
        self.register_buffer("fitted", torch.tensor(False))  # True once trained and standardised

    # -- cells ----------------------------------------------------------------------------------

    def encode_cells(self, x: Tensor) -> Tensor:
        """Frames (N, 3, H, W) in [0, 1] -> raw (unstandardised) cells (N, C_z, h, w)."""
        return self.encoder(x * 2.0 - 1.0)

    def decode_cells(self, cells: Tensor) -> Tensor:
        """Raw cells (N, C_z, h, w) -> frames (N, 3, H, W), unclamped."""
        return (self.decoder(cells) + 1.0) * 0.5

    def set_standardisation(self, mean: Tensor, std: Tensor) -> None:
        """Per-channel statistics of the trained encoder's cells; marks the autoencoder fitted."""
        self.latent_mean.copy_(mean)
        self.latent_std.copy_(std.clamp(min=1e-6))
        self.fitted.fill_(True)

    def freeze(self) -> ConvAutoencoder:
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    def train(self, mode: bool = True) -> ConvAutoencoder:
        return super().train(mode and any(p.requires_grad for p in self.parameters()))  # frozen: always eval

    # -- tokens (the LatentEncoder interface) ----------------------------------------------------

    def encode(self, frames: Tensor) -> Tensor:
        """(B, T, 3, H, W) in [0, 1] -> standardised tokens (B, T, S, C_z p^2)."""
        if not bool(self.fitted):
            raise RuntimeError("the autoencoder latent is not trained: stage 2 fits it before use (train_latents)")
        b, t = frames.shape[:2]
        cells = self.encode_cells(frames.reshape(b * t, *frames.shape[2:]))  # (BT, C_z, h, w)
        cells = (cells - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]
        return self._patchify(cells).reshape(b, t, self.tokens_per_frame, self.channels)

    def token_cells(self, tokens: Tensor) -> Tensor:
        """Standardised tokens (N, S, C) -> standardised cells (N, C_z, h, w)."""
        return self._unpatchify(tokens)

    def decode(self, tokens: Tensor) -> Tensor:
        """Standardised tokens (..., S, C) -> frames (..., 3, H, W) in [0, 1]."""
        lead = tokens.shape[:-2]
        cells = self._unpatchify(tokens.reshape(-1, self.tokens_per_frame, self.channels))  # (N, C_z, h, w)
        cells = cells * self.latent_std[:, None, None] + self.latent_mean[:, None, None]
        frames = self.decode_cells(cells).clamp(0.0, 1.0)
        return frames.reshape(*lead, *frames.shape[1:])

    def _patchify(self, cells: Tensor) -> Tensor:
        n, c, h, w = cells.shape
        p = self.cfg.token_patch
        x = cells.reshape(n, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)  # (N, h/p, w/p, C_z, p, p)
        return x.reshape(n, (h // p) * (w // p), c * p * p)  # (N, S, C)

    def _unpatchify(self, tokens: Tensor) -> Tensor:
        n = tokens.shape[0]
        p, c = self.cfg.token_patch, self.cfg.latent_channels
        h, w = self.grid
        x = tokens.reshape(n, h // p, w // p, c, p, p).permute(0, 3, 1, 4, 2, 5)  # (N, C_z, h/p, p, w/p, p)
        return x.reshape(n, c, h, w)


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
