"""Instruction-prefix soft targets for Semantic Progress Alignment (paper Sec. 4.2).

For an episode of T frames and an instruction of M tokens (special tokens excluded):

    r_t     = t / (T - 1)                 normalized temporal progress
    mu_t    = 1 + r_t (M - 1)             instruction-prefix centre
    y_{t,j} = exp(-(j - mu_t)^2 / 2 sigma^2) / sum_k exp(-(k - mu_t)^2 / 2 sigma^2),  j = 1..M

padded with zeros to the dataset's largest M, with a mask of the M real positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PrefixConfig:
    sigma: float = 1.0  # sigma of the Gaussian soft target, in prefix positions (paper: "controls the width")

    def __post_init__(self) -> None:
        if not self.sigma > 0:
            raise ValueError(f"sigma = {self.sigma} must be > 0")


def progress_time(num_frames: int) -> np.ndarray:
    """r_t = t / (T - 1), float64 (T,); a one-frame episode has r_0 = 0."""
    if num_frames <= 1:
        return np.zeros(num_frames)
    return np.arange(num_frames) / (num_frames - 1)


def prefix_centres(num_frames: int, num_tokens: int) -> np.ndarray:
    """mu_t = 1 + r_t (M - 1)."""
    return 1.0 + progress_time(num_frames) * (num_tokens - 1)


def prefix_targets(num_frames: int, num_tokens: int, sigma: float, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(y (T, width) float64, mask (width,) bool): soft targets over j = 1..M, zero past M."""
    if num_tokens < 1:
        raise ValueError(f"an instruction needs at least one token, got M = {num_tokens}")
    if width < num_tokens:
        raise ValueError(f"width = {width} is smaller than M = {num_tokens}")
    j = np.arange(1, num_tokens + 1)  # (M,)
    mu = prefix_centres(num_frames, num_tokens)[:, None]  # (T, 1)
    logits = -((j[None, :] - mu) ** 2) / (2.0 * sigma**2)  # (T, M)
    logits -= logits.max(axis=1, keepdims=True)  # stable softmax
    y = np.exp(logits)
    y /= y.sum(axis=1, keepdims=True)
    out = np.zeros((num_frames, width))
    out[:, :num_tokens] = y
    mask = np.zeros(width, dtype=bool)
    mask[:num_tokens] = True
    return out, mask
