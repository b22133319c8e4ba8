"""Rectified flow matching for both streams, on LeRobot's Fast-WAM scheduler.

LeRobot's ``WanContinuousFlowMatchScheduler`` (``lerobot.policies.fastwam``) does the
arithmetic: x_sigma = (1 - sigma) x_0 + sigma eps, target velocity v = eps - x_0, shifted
training times sigma = shift u / (1 + (shift - 1) u) with u ~ U(0, 1), and Euler steps
x <- x + v (sigma_next - sigma) on the shifted inference grid. This module only adapts it to
sigma in [0, 1] (the scheduler works in timesteps = 1000 sigma) and adds the masked loss.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class FlowConfig:
    """Flow-matching hyper-parameters (both streams)."""

    train_shift: float = 1.0  # shift of the training-time distribution (1 = uniform sigma)
    infer_shift: float = 1.0  # shift of the Euler grid at inference
    infer_steps: int = 10  # Euler steps of sampling

    def __post_init__(self) -> None:
        if self.train_shift <= 0 or self.infer_shift <= 0:
            raise ValueError(f"flow shifts must be > 0, got train {self.train_shift}, infer {self.infer_shift}")
        if self.infer_steps < 1:
            raise ValueError(f"flow.infer_steps must be >= 1, got {self.infer_steps}")


class RectifiedFlow:
    """sigma sampling, noising, velocity targets and the Euler grid (LeRobot's scheduler underneath)."""

    def __init__(self, cfg: FlowConfig) -> None:
        from lerobot.policies.fastwam.wan.video_dit import WanContinuousFlowMatchScheduler

        self.cfg = cfg
        self.train = WanContinuousFlowMatchScheduler(shift=cfg.train_shift)
        self.infer = WanContinuousFlowMatchScheduler(shift=cfg.infer_shift)
        self.scale = float(self.train.num_train_timesteps)

    def sample_sigma(self, batch: int, device: torch.device, generator: torch.Generator | None = None) -> Tensor:
        """Training sigma (B,) in (0, 1]."""
        if generator is None:
            return self.train.sample_training_t(batch, device, torch.float32) / self.scale
        u = torch.rand(batch, generator=generator, device=device)
        return self.train._phi(u, self.train.shift)

    def noise(self, x0: Tensor, eps: Tensor, sigma: Tensor) -> Tensor:
        """x_sigma = (1 - sigma) x_0 + sigma eps, sigma (B,)."""
        return self.train.add_noise(x0, eps, sigma * self.scale)

    @staticmethod
    def target(x0: Tensor, eps: Tensor) -> Tensor:
        """Velocity v = eps - x_0."""
        return eps - x0

    def grid(self, device: torch.device) -> tuple[Tensor, Tensor]:
        """Euler grid: sigmas (K,) from 1 down, and deltas sigma_next - sigma (K,), summing to -1."""
        timesteps, deltas = self.infer.build_inference_schedule(self.cfg.infer_steps, device, torch.float32)
        return timesteps / self.scale, deltas

    @staticmethod
    def step(x: Tensor, velocity: Tensor, delta: Tensor) -> Tensor:
        from lerobot.policies.fastwam.wan.video_dit import WanContinuousFlowMatchScheduler

        return WanContinuousFlowMatchScheduler.step(velocity, delta, x)


MaskedMean = Callable[[Tensor, Tensor], Tensor]  # (values, keep) -> mean of values where keep


def local_masked_mean(values: Tensor, keep: Tensor) -> Tensor:
    """Mean of ``values`` where ``keep`` (same shape); 0 when nothing is kept."""
    k = keep.to(values.dtype)
    return (values * k).sum() / k.sum().clamp(min=1.0)


def squared_error(pred: Tensor, target: Tensor) -> Tensor:
    """Per-token squared error averaged over channels: (B, N, C) -> (B, N)."""
    return ((pred - target) ** 2).mean(-1)
