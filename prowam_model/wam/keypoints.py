"""Spatial-softmax keypoints of the current frame's latent cells: where things are, as coordinates.

A small trainable convolution over the frozen latent's cell grid of O_t gives K score maps; a spatial
softmax of each map (learned temperature) gives its expected position (x, y) in [-1, 1] and the
softmax-weighted features there (what is at that position)::

    cells (B, C_cell, h, w) --conv 3x3, SiLU, conv 3x3, SiLU--> features (B, W, h, w)
        --conv 1x1--> K maps --softmax over h w / temperature--> a (B, K, h w)
        keypoint k = [sum_i a_ki (x_i, y_i), sum_i a_ki features_i]   -> (B, K, 2 + W)

The coordinates are linear in an object's position in the image, which a transformer reading grid
tokens has to learn from the positional embeddings instead; robot-learning policies (robomimic,
Diffusion Policy) read their images through the same spatial softmax. The module is trained with the
WAM (it reads the frozen latent; nothing flows back into it). Not in the paper: the WAM's extra context
tokens (``WAMConfig.keypoints``, 0 = off).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class SpatialSoftmaxKeypoints(nn.Module):
    def __init__(self, in_channels: int, keypoints: int, width: int) -> None:
        super().__init__()
        self.keypoints = keypoints
        self.out_dim = 2 + width
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, padding=1), nn.SiLU(), nn.Conv2d(width, width, 3, padding=1), nn.SiLU()
        )
        self.scores = nn.Conv2d(width, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(1))

    def forward(self, cells: Tensor) -> Tensor:
        """cells (B, C, h, w) -> keypoints (B, K, 2 + W): expected (x, y) in [-1, 1] (x across, y down), features."""
        b, _, h, w = cells.shape
        f = self.features(cells)  # (B, W, h, w)
        a = (self.scores(f).flatten(2) / self.log_temperature.exp()).softmax(dim=-1)  # (B, K, h w)
        ys, xs = torch.meshgrid(
            torch.linspace(-1.0, 1.0, h, device=cells.device, dtype=cells.dtype),
            torch.linspace(-1.0, 1.0, w, device=cells.device, dtype=cells.dtype),
            indexing="ij",
        )
        grid = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # (h w, 2)
        xy = a @ grid  # (B, K, 2)
        feats = a @ f.flatten(2).transpose(1, 2)  # (B, K, W)
        return torch.cat([xy, feats], dim=-1)
