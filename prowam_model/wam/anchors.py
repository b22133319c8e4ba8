"""Where the next interactions happen: interaction anchors located in O_t, as context tokens.

Not in the paper (see docs/architecture.md). The gate labels of ``label-gates`` mark each
episode's gripper anchors (the frames where the gripper closes or opens) and the end-effector
position there (``prowam.ee_pos``, forward kinematics). With the camera's calibration, that
position projects to the pixel where the interaction will take place; in a pick-and-place
demonstration the first anchor is the grasp (the object's pixel) and the second the release
(the place spot). The head learns to find those pixels in the current frame:

    O_t (B, 3, H, W) --3 x (conv 3x3, SiLU)--> features f (B, W_a, H, W)
    instruction tokens (B, M, D_t) + token position --cross-attention from K learned queries--> q (B, K, W_a)
    logits_k = <q_k, f> / sqrt(W_a)  (B, K, H W) --softmax--> soft-argmax (u_k, v_k) in [-1, 1]

trained with the cross-entropy against a Gaussian around the projected anchor (a frame counts for
anchor k while that anchor lies ahead of it). Each position is also back-projected through the
calibration onto the horizontal plane at that anchor's mean height in the training set (a table-top:
the grasp and the release happen at a known height), and [u, v, u^2, v^2, u v, normalised world
position] enter the WAM's context as K tokens (without gradient back into the head).

With ``wam.anchor_frame`` (end-effector chunks) the chunk's positions are also expressed relative to one
of these table positions, the current phase's anchor: the phase of frame t is the number of times the
gripper command crossed the midpoint of its training range in a_0 .. a_{t-1-delay} (so the policy counts it
from the commands it executed; ``wam.anchor_switch_delay`` keeps the grasp's dwell and lift on the object),
and a chunk is "hover 15 cm above it, descend, close" wherever the cube lies. In training the
origin is the recorded anchor's pixel back-projected the same way, online the head's.

The query reads the instruction, so "the red cube" and "the blue plate" pick their own pixels. It
is the dense, per-pixel target that lets a few hundred scenes teach the localisation a grasp needs
(a regression of the table position from the same features reaches a fraction of that precision at
the same budget: docs/results.md).

Image coordinates: x across, y down, in [-1, 1] from the image's left/top edge to its right/bottom
edge; the centre of pixel j of a side of n pixels is (2 j + 1) / n - 1, at any resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class CameraConfig:
    """Pinhole calibration of the camera the WAM sees (OpenCV optical frame: x right, y down, z forward)."""

    width: int = 0  # pixels of the calibrated image (any resolution the WAM reads is scaled from it)
    height: int = 0
    fx: float = 0.0  # focal lengths and principal point, pixels (centre of pixel i at i)
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    # world <- camera, row-major 4 x 4; "world" is the frame of prowam.ee_pos (the robot model's root)
    T_world_camera: list[list[float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1 or not (self.fx > 0 and self.fy > 0):
            raise ValueError(
                f"camera: width, height, fx and fy must be > 0, got {self.width}, {self.height}, {self.fx}, {self.fy}"
            )
        T = np.asarray(self.T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"camera: T_world_camera must be a finite 4 x 4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4):
            raise ValueError(f"camera: the rotation of T_world_camera is not orthonormal: {R.tolist()}")

    def project(self, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> normalised image coordinates (N, 2) in [-1, 1] and whether each is in view."""
        T = np.asarray(self.T_world_camera, dtype=np.float64)
        p_cam = (np.asarray(p_world, dtype=np.float64).reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]  # (N, 3)
        z = p_cam[:, 2]
        ahead = z > 1e-6
        zs = np.where(ahead, z, 1.0)
        u = self.fx * p_cam[:, 0] / zs + self.cx  # pixels, centre of pixel i at i
        v = self.fy * p_cam[:, 1] / zs + self.cy
        uv = np.stack([(2.0 * u + 1.0) / self.width - 1.0, (2.0 * v + 1.0) / self.height - 1.0], axis=1)
        inside = ahead & (np.abs(uv) <= 1.0).all(axis=1)
        return uv.astype(np.float32), inside


def backproject(uv: Tensor, camera: CameraConfig, height: Tensor) -> Tensor:
    """Normalised image positions (B, K, 2) -> world points (B, K, 3) where each pixel's ray meets the horizontal
    plane z = height[k] (K,): the anchor's 3D position on a table-top, from the calibration alone."""
    T = torch.as_tensor(camera.T_world_camera, dtype=uv.dtype, device=uv.device)
    u = ((uv[..., 0] + 1.0) * camera.width - 1.0) / 2.0  # pixels, centre of pixel i at i
    v = ((uv[..., 1] + 1.0) * camera.height - 1.0) / 2.0
    ray_cam = torch.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, torch.ones_like(u)], dim=-1)
    ray = ray_cam @ T[:3, :3].T  # (B, K, 3) in the world
    scale = (height.to(uv.dtype) - T[2, 3]) / torch.where(
        ray[..., 2].abs() < 1e-6, torch.full_like(u, -1e-6), ray[..., 2]
    )
    return T[:3, 3] + scale[..., None] * ray


def pixel_grid(h: int, w: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """(h w, 2) normalised (x, y) of the pixel centres, row-major."""
    ys = (2.0 * torch.arange(h, device=device, dtype=dtype) + 1.0) / h - 1.0
    xs = (2.0 * torch.arange(w, device=device, dtype=dtype) + 1.0) / w - 1.0
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)


def anchor_targets(
    ee_pos: np.ndarray, anchor_flag: np.ndarray, camera: CameraConfig, anchors: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode's targets: the image position (T, K, 2) of each of its first K gripper anchors, whether
    frame t counts for anchor k (T, K) (the anchor exists, lies at or after t, and is in view), and the
    anchors' world positions (K, 3) (NaN for an anchor the episode does not have).

    ``ee_pos`` (T, 3) is prowam.ee_pos, ``anchor_flag`` (T,) prowam.anchor_gripper; an anchor is the first
    frame of each run of flagged frames."""
    flag = np.asarray(anchor_flag).reshape(-1) > 0.5
    ee = np.asarray(ee_pos, dtype=np.float64).reshape(len(flag), -1)[:, :3]  # the first arm
    starts = [i for i in np.flatnonzero(flag) if i == 0 or not flag[i - 1]][:anchors]
    uv = np.zeros((len(flag), anchors, 2), dtype=np.float32)
    valid = np.zeros((len(flag), anchors), dtype=bool)
    where = np.full((anchors, 3), np.nan, dtype=np.float32)
    if starts:
        points, inside = camera.project(ee[starts])
        for k, (t_k, p, ok) in enumerate(zip(starts, points, inside, strict=True)):
            uv[:, k] = p
            valid[: t_k + 1, k] = ok
            where[k] = ee[t_k]
    return uv, valid, where


class AnchorHead(nn.Module):
    """Instruction-conditioned heat maps over O_t's pixels; K soft-argmax positions (see the module docstring)."""

    def __init__(self, text_dim: int, anchors: int, width: int) -> None:
        super().__init__()
        self.anchors, self.width = anchors, width
        self.features = nn.Sequential(
            nn.Conv2d(3, width, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(width, width, 3, padding=1),
        )
        self.text_in = nn.Linear(text_dim, width)
        self.queries = nn.Parameter(torch.randn(anchors, width) * 0.1)
        self.attend = nn.MultiheadAttention(width, 1, batch_first=True)
        self.query_out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width))

    def text_positions(self, m: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        """(M, W) sinusoidal position of each instruction token (the word order tells cube from plate)."""
        pos = torch.arange(m, device=device, dtype=dtype)[:, None]
        freq = torch.exp(-math.log(100.0) * torch.arange(0, self.width, 2, device=device, dtype=dtype) / self.width)
        pe = torch.zeros(m, self.width, device=device, dtype=dtype)
        pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
        return pe

    def logits(self, image: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
        """image (B, 3, H, W) in [0, 1], text (B, M, D_t) -> heat-map logits (B, K, H W)."""
        b, m = text.shape[:2]
        f = self.features(image * 2.0 - 1.0).flatten(2)  # (B, W_a, H W)
        keys = self.text_in(text) + self.text_positions(m, text.device, text.dtype)  # (B, M, W_a)
        q0 = self.queries.expand(b, -1, -1)  # (B, K, W_a)
        q, _ = self.attend(q0, keys, keys, key_padding_mask=~text_mask.bool(), need_weights=False)
        q = self.query_out(q + q0)  # (B, K, W_a)
        return torch.einsum("bkw,bwn->bkn", q, f) / math.sqrt(self.width)

    def forward(self, image: Tensor, text: Tensor, text_mask: Tensor) -> tuple[Tensor, Tensor]:
        """(logits (B, K, H W), positions (B, K, 2) = the soft-argmax of each heat map)."""
        logits = self.logits(image, text, text_mask)
        grid = pixel_grid(image.shape[-2], image.shape[-1], image.device, image.dtype)  # (H W, 2)
        return logits, logits.softmax(dim=-1) @ grid


def anchor_loss(logits: Tensor, image_hw: tuple[int, int], target_uv: Tensor, valid: Tensor, sigma: float) -> Tensor:
    """Per-frame cross-entropy (B,) of the heat maps against Gaussians of std ``sigma`` (normalised image units)
    around the targets (B, K, 2), averaged over a frame's valid anchors (0 where it has none)."""
    grid = pixel_grid(*image_hw, logits.device, logits.dtype)  # (N, 2)
    d2 = ((grid[None, None] - target_uv[:, :, None].to(logits.dtype)) ** 2).sum(-1)  # (B, K, N)
    target = F.softmax(-d2 / (2.0 * sigma**2), dim=-1)
    ce = -(target * logits.log_softmax(dim=-1)).sum(-1)  # (B, K)
    v = valid.to(logits.dtype)
    return (ce * v).sum(-1) / v.sum(-1).clamp(min=1.0)


def anchor_features(uv: Tensor) -> Tensor:
    """(B, K, 2) positions -> (B, K, 5) [u, v, u^2, v^2, u v]: the camera's curvature for a linear layer."""
    u, v = uv[..., :1], uv[..., 1:]
    return torch.cat([u, v, u * u, v * v, u * v], dim=-1)


def anchor_statistics(positions: np.ndarray, anchors: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the training episodes' anchor positions (N, K, 3) (NaN where missing): each anchor's mean height (K,)
    (the plane its pixel is back-projected onto) and the mean and std (3,) of all anchor positions (their
    normalisation as tokens)."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, anchors, 3)
    if not np.isfinite(p).any():
        raise ValueError("no training episode has a gripper anchor in view")
    flat = p.reshape(-1, 3)
    flat = flat[np.isfinite(flat).all(axis=1)]
    height = np.array([np.nanmean(p[:, k, 2]) if np.isfinite(p[:, k, 2]).any() else flat[:, 2].mean()
                       for k in range(anchors)])  # fmt: skip
    return height.astype(np.float32), flat.mean(0).astype(np.float32), np.maximum(flat.std(0), 1e-3).astype(np.float32)


def gripper_crossings(command: np.ndarray, threshold: float) -> np.ndarray:
    """The frames i (ascending) where the gripper command (T,) is on the other side of ``threshold`` than at i-1."""
    above = np.asarray(command, dtype=np.float64).reshape(-1) > threshold
    return np.flatnonzero(above[1:] != above[:-1]) + 1


def phase_at(crossings: np.ndarray | list[int], t: int, delay: int = 0) -> int:
    """The phase of frame t: the crossings at frames i with i + 1 + delay <= t (a_i executed, then ``delay``
    more frames)."""
    return int(np.count_nonzero(np.asarray(crossings, dtype=np.int64) + 1 + delay <= t))


def gripper_phases(command: np.ndarray, threshold: float, delay: int = 0) -> np.ndarray:
    """(T,) long: ``phase_at`` of every frame, for the gripper command (T,) of one episode (0 at t = 0)."""
    crossings = gripper_crossings(command, threshold)
    t = np.arange(len(np.asarray(command).reshape(-1)))
    return np.searchsorted(crossings + 1 + delay, t, side="right").astype(np.int64)


def phase_threshold(commands: np.ndarray) -> float:
    """The midpoint of the gripper command's range (its 1st and 99th percentiles) over the training frames."""
    c = np.asarray(commands, dtype=np.float64).reshape(-1)
    lo, hi = np.percentile(c, [1.0, 99.0])
    if not hi - lo > 1e-6:
        raise ValueError(f"wam.anchor_frame: the gripper command is constant ({lo:.6g}): no phases can be read")
    return float((lo + hi) / 2.0)
