"""The joint video-action World Action Model with HPIM (paper Sec. 3.1 and 4.3), small backbone.

Future video latents come from a frozen encoder behind ``LatentEncoder`` (``prowam_model.wam.latents``; default:
a small convolutional autoencoder fitted on the training frames, then frozen; the paper's is the
frozen Wan2.2 VAE); both streams are trained by
rectified flow matching (``flow.py``) in one Mixture-of-Transformers (``mot.py``); HPIM
(``hpim.py``) turns the frozen SS-DTPE progress tokens into an additive bias on the
action-query -> future-key logits. Variants (``WAMConfig.variant``):

- ``prowam``: joint mask + HPIM modulation; with ``progress_routing = "hpim"`` (default, the paper's)
  Z_t reaches the WAM only through HPIM's gate and relevance, with ``"hpim+context"`` (not in the
  paper) also as progress tokens in the shared context;
- ``no_hpim``: the paper's "SS-DTPE only" (progress tokens in the context, no modulation);
- ``action_only``: the paper's action-only WAM: the action -> future pathway cut, no progress input
  (L_vid kept);
- ``joint``: the plain joint WAM (no progress at all).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prowam_data.tomlconfig import from_table, to_table
from prowam_model.wam.anchors import AnchorHead, CameraConfig, anchor_features, anchor_loss, backproject
from prowam_model.wam.ee_actions import ACTION_SPACES
from prowam_model.wam.flow import FlowConfig, MaskedMean, RectifiedFlow, local_masked_mean, squared_error
from prowam_model.wam.hpim import HPIM, HPIMConfig, mask_bias, modulation_bias
from prowam_model.wam.keypoints import SpatialSoftmaxKeypoints
from prowam_model.wam.latents import (
    LATENTS,
    AutoencoderConfig,
    ConvAutoencoder,
    LatentEncoder,
    PooledPixelLatents,
    sincos_2d,
)
from prowam_model.wam.mot import ContextCache, Layout, MoT, StepModulations, joint_mask

VARIANTS = ("prowam", "no_hpim", "action_only", "joint")
PROGRESS_SOURCES = ("ss_dtpe", "stateless", "time_only")
SPATIAL_POS = ("sincos", "learned")
PROGRESS_ROUTINGS = ("hpim", "hpim+context")


@dataclass
class WAMConfig:
    """Every hyper-parameter of the small joint WAM; defaults are the CPU preset."""

    dim: int = 128  # width of both experts' tokens
    heads: int = 4  # heads of the shared attention
    ffn_mult: int = 2  # expert FFN inner width = ffn_mult * dim
    layers: int = 4  # N_blk (>= 3, else the HPIM schedule is delta everywhere)
    action_horizon: int = 16  # H_a (paper: 32)
    future_frames: int = 2  # future latent frames (paper: 2, i.e. F1:F2 after the Wan VAE)
    frame_stride: int = 8  # dataset frames between latent frames (paper: 4 pixel frames x 4x VAE time stride)
    image_size: tuple[int, int] = (64, 64)  # (H, W) of O_t
    latent: str = "autoencoder"  # frozen video-latent encoder, one of LATENTS (paper: the frozen Wan2.2 VAE)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)  # latent = "autoencoder"
    latent_resolution: int = 16  # pooled_pixels: images are average-pooled to this many pixels per side
    latent_patch: int = 4  # pooled_pixels: patch side on the pooled image -> (res / patch)^2 tokens per frame
    spatial_pos: str = "sincos"  # position of a latent token in its frame: fixed 2D "sincos" (DiT's) | "learned"
    keypoints: int = 0  # K spatial-softmax keypoints of O_t's latent cells as extra context tokens (not in the paper)
    keypoint_width: int = 32  # channels of the keypoint convolution (and features per keypoint)
    # K interaction anchors located in O_t's pixels as extra context tokens (wam.anchors; not in the paper):
    # training needs `camera`, the calibration that projects prowam.ee_pos at each gripper anchor to its pixel
    anchors: int = 0
    anchor_width: int = 32  # channels of the anchor head's convolutions and queries
    anchor_sigma: float = 0.03  # std of the target heat map, normalised image units (2 / 64: one 64-px pixel)
    lambda_anchor: float = 1.0  # weight of the anchor heat-map cross-entropy in the stage-2 loss
    camera: CameraConfig | None = None
    # with anchors and action_space = "ee": the chunk's end-effector positions relative to the table position of
    # the anchor of the current phase (the number of gripper-command crossings so far), plus a token of the end
    # effector's offset from it (wam.anchors; not in the paper)
    anchor_frame: bool = False
    # frames after a gripper-command crossing before the frame moves on to the next anchor: the grasp's dwell and
    # lift stay relative to the object (the demonstrations here hold 8 frames, then lift for 9 to 12)
    anchor_switch_delay: int = 0
    variant: str = "prowam"  # one of VARIANTS
    progress_source: str = "ss_dtpe"  # one of PROGRESS_SOURCES ("no SS-DTPE" = stateless; "time-only")
    # prowam variant: where Z_t reaches the WAM. "hpim" (the paper): only through HPIM's gate and relevance;
    # "hpim+context": also as progress tokens in the shared context (not in the paper; the earlier default here)
    progress_routing: str = "hpim"
    use_state: bool = True  # a proprioception token in the context (never into the gate)
    # "joint": chunks of the dataset's actions; "ee": of end-effector targets (FK of the joint targets), turned
    # back into joint targets by inverse kinematics online (wam.ee_actions; not in the paper)
    action_space: str = "joint"
    lambda_vid: float = 1.0  # weight of L_vid (eq:wam_loss uses 1)
    mean_episode_length: float = 100.0  # training set's mean length in frames ("time_only"; set by the trainer)
    hpim: HPIMConfig = field(default_factory=HPIMConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)

    def __post_init__(self) -> None:
        if isinstance(self.hpim, dict):
            self.hpim = HPIMConfig.from_dict(self.hpim)
        if isinstance(self.flow, dict):
            self.flow = FlowConfig(**self.flow)
        if isinstance(self.autoencoder, dict):
            self.autoencoder = AutoencoderConfig(**self.autoencoder)
        if isinstance(self.camera, dict):
            self.camera = CameraConfig(**self.camera)
        if self.anchors < 0 or self.anchor_width < 1 or not self.anchor_sigma > 0 or not self.lambda_anchor >= 0:
            raise ValueError(
                f"wam.anchors ({self.anchors}) must be >= 0, wam.anchor_width ({self.anchor_width}) >= 1, "
                f"wam.anchor_sigma ({self.anchor_sigma}) > 0 and wam.lambda_anchor ({self.lambda_anchor}) >= 0"
            )
        if self.anchor_frame and (self.anchors < 1 or self.action_space != "ee"):
            raise ValueError(
                f"wam.anchor_frame needs wam.anchors >= 1 and wam.action_space = 'ee', got anchors = {self.anchors} "
                f"and action_space = {self.action_space!r}"
            )
        if self.anchor_switch_delay < 0:
            raise ValueError(f"wam.anchor_switch_delay must be >= 0 frames, got {self.anchor_switch_delay}")
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        for name in ("dim", "heads", "ffn_mult", "layers", "action_horizon", "future_frames", "frame_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"wam.{name} must be >= 1, got {getattr(self, name)}")
        if self.keypoints < 0 or self.keypoint_width < 1:
            raise ValueError(
                f"wam.keypoints must be >= 0 and wam.keypoint_width >= 1, got {self.keypoints}, {self.keypoint_width}"
            )
        if self.dim % self.heads:
            raise ValueError(f"wam.dim ({self.dim}) must be divisible by wam.heads ({self.heads})")
        if self.progress_routing not in PROGRESS_ROUTINGS:
            raise ValueError(f"wam.progress_routing must be one of {PROGRESS_ROUTINGS}, got {self.progress_routing!r}")
        if self.spatial_pos not in SPATIAL_POS:
            raise ValueError(f"wam.spatial_pos must be one of {SPATIAL_POS}, got {self.spatial_pos!r}")
        if self.spatial_pos == "sincos" and self.dim % 4:
            raise ValueError(f"wam.spatial_pos = 'sincos' needs wam.dim divisible by 4, got {self.dim}")
        for name, allowed in (
            ("variant", VARIANTS), ("progress_source", PROGRESS_SOURCES), ("latent", LATENTS),
            ("action_space", ACTION_SPACES),
        ):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise ValueError(f"wam.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.latent == "autoencoder":
            self.autoencoder.cells(self.image_size)  # raises when cells and tokens do not tile the image
        else:
            if self.latent_resolution % self.latent_patch:
                raise ValueError(
                    f"wam.latent_resolution ({self.latent_resolution}) must be divisible by "
                    f"wam.latent_patch ({self.latent_patch})"
                )
            for axis, size in zip("HW", self.image_size, strict=True):
                if size % self.latent_resolution:
                    raise ValueError(
                        f"wam.image_size {axis}={size} must be divisible by "
                        f"wam.latent_resolution ({self.latent_resolution})"
                    )

    @property
    def uses_progress(self) -> bool:
        """Z_t (or its stand-in) enters the WAM: every variant but the plain joint and the action-only WAM."""
        return self.variant not in ("joint", "action_only")

    @property
    def uses_hpim(self) -> bool:
        return self.variant == "prowam"

    @property
    def progress_in_context(self) -> bool:
        """Progress tokens in the shared context: every progress variant but prowam with routing "hpim"."""
        return self.uses_progress and not (self.uses_hpim and self.progress_routing == "hpim")

    @property
    def action_sees_future(self) -> bool:
        return self.variant != "action_only"

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists; nested configs become dicts)."""
        return to_table(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WAMConfig:
        """Inverse of ``to_dict``; unknown keys and wrong types are an error."""
        return from_table(cls, data, defaults={"spatial_pos": "learned"})  # saved before the switch: learned


def make_latent_encoder(cfg: WAMConfig) -> LatentEncoder:
    """The frozen latent encoder of ``cfg.latent`` (an autoencoder is built untrained: the trainer fits or loads it)."""
    if cfg.latent == "autoencoder":
        with torch.random.fork_rng(devices=[]):  # weights come from training or a checkpoint, not from this draw
            return ConvAutoencoder(cfg.autoencoder, cfg.image_size).freeze()
    return PooledPixelLatents(cfg.latent_resolution, cfg.latent_patch)


@dataclass
class WAMBatch:
    """One frame per row; everything normalised (state and action with the dataset's stats)."""

    image: Tensor  # (B, 3, H, W) O_t in [0, 1]
    future_images: Tensor  # (B, N_f, 3, H, W) frames t + k * stride, k = 1..N_f (padded past the end)
    future_valid: Tensor  # bool (B, N_f)
    state: Tensor  # (B, D_s)
    text: Tensor  # (B, M, D_t) token features c_i
    text_mask: Tensor  # bool (B, M)
    z: Tensor  # (B, P, D_p) Z_t from the frozen SS-DTPE
    z_prev: Tensor  # (B, P, D_p) Z_{t-1} (Z_{-1} at t = 0)
    prev_action: Tensor  # (B, A) a_{t-1} (zeros at t = 0)
    t_norm: Tensor  # (B,) t / mean training episode length
    actions: Tensor  # (B, H_a, A) a_t .. a_{t+H_a-1}
    action_valid: Tensor  # bool (B, H_a)
    gate_target: Tensor  # (B,) y^d
    gate_valid: Tensor  # bool (B,)
    # (B, 1 + N_f, S, C) frozen latents of O_t and its futures, when precomputed (stage 2 caches them
    # per episode); None: the WAM encodes ``image`` and ``future_images`` itself
    latents: Tensor | None = None
    # wam.anchors > 0, training: normalised image positions (B, K, 2) of the episode's gripper anchors and
    # whether each counts for the frame (B, K) (wam.anchors.anchor_targets); None at inference
    anchor_uv: Tensor | None = None
    anchor_valid: Tensor | None = None
    # wam.anchor_frame: the phase (B,) long, gripper-command crossings in a_0 .. a_{t-1-delay} (training, online)
    anchor_phase: Tensor | None = None

    def to(self, device: torch.device, dtype: torch.dtype | None = None) -> WAMBatch:
        """On ``device``; floating tensors also cast to ``dtype`` when given."""

        def move(x: Tensor | None) -> Tensor | None:
            if x is None:
                return None
            return x.to(device, dtype) if dtype is not None and x.is_floating_point() else x.to(device)

        return WAMBatch(**{f.name: move(getattr(self, f.name)) for f in fields(self)})


@dataclass
class FlowNoise:
    """Flow times (B,) and Gaussian noise of both streams for one training batch."""

    sigma_v: Tensor  # (B,)
    sigma_a: Tensor  # (B,)
    eps_v: Tensor  # (B, F, C)
    eps_a: Tensor  # (B, H_a, A)

    def rows(self, index: slice) -> FlowNoise:
        return FlowNoise(self.sigma_v[index], self.sigma_a[index], self.eps_v[index], self.eps_a[index])

    def to(self, dtype: torch.dtype) -> FlowNoise:
        return FlowNoise(self.sigma_v.to(dtype), self.sigma_a.to(dtype), self.eps_v.to(dtype), self.eps_a.to(dtype))


@dataclass
class WAMOutput:
    loss: Tensor
    parts: dict[str, Tensor]  # act, vid, gate (detached copies for logging are the caller's)
    gate: Tensor  # d_t (B,)
    gate_logit: Tensor | None


class StatelessProgress(nn.Module):
    """The "no SS-DTPE" ablation: P tokens from the stateless context (O_t, a_{t-1}, L)."""

    def __init__(self, obs_dim: int, action_dim: int, text_dim: int, tokens: int, dim: int) -> None:
        super().__init__()
        self.tokens, self.dim = tokens, dim
        self.net = nn.Sequential(
            nn.Linear(obs_dim + action_dim + text_dim, dim), nn.GELU(), nn.Linear(dim, tokens * dim)
        )

    def forward(self, obs: Tensor, prev_action: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
        m = text_mask.to(text.dtype).unsqueeze(-1)
        text_mean = (text * m).sum(1) / m.sum(1).clamp(min=1.0)  # (B, D_t)
        x = torch.cat([obs.mean(1), prev_action, text_mean], dim=-1)
        return self.net(x).reshape(-1, self.tokens, self.dim)  # (B, P, D_p)


class TimeProgress(nn.Module):
    """The "time-only" progress source: P tokens from an embedding of t / mean episode length."""

    def __init__(self, tokens: int, dim: int) -> None:
        super().__init__()
        self.tokens, self.dim = tokens, dim
        self.net = nn.Sequential(nn.Linear(16, dim), nn.GELU(), nn.Linear(dim, tokens * dim))
        self.register_buffer("freqs", torch.logspace(0, 2, 8), persistent=False)

    def forward(self, t_norm: Tensor) -> Tensor:
        args = t_norm[:, None] * self.freqs  # (B, 8)
        return self.net(torch.cat([torch.sin(args), torch.cos(args)], -1)).reshape(-1, self.tokens, self.dim)


def progress_sources(
    cfg: WAMConfig, obs_dim: int, action_dim: int, text_dim: int, tokens: int, dim: int
) -> tuple[StatelessProgress | None, TimeProgress | None]:
    """The stand-in progress module of ``wam.progress_source`` ("stateless" or "time_only"); None for SS-DTPE's."""
    source = cfg.progress_source if cfg.uses_progress else None
    return (
        StatelessProgress(obs_dim, action_dim, text_dim, tokens, dim) if source == "stateless" else None,
        TimeProgress(tokens, dim) if source == "time_only" else None,
    )


def source_progress(
    cfg: WAMConfig,
    stateless: StatelessProgress | None,
    time_progress: TimeProgress | None,
    batch: WAMBatch,
    cur_obs: Tensor,
) -> tuple[Tensor, Tensor]:
    """(Z_t, Z_{t-1}) (B, P, D_p) of the configured source: the batch's SS-DTPE tokens, or a stand-in's from
    the current-frame latent tokens ``cur_obs`` (B, S, C), a_{t-1} and the instruction, or from t."""
    if stateless is not None:
        z = stateless(cur_obs, batch.prev_action, batch.text, batch.text_mask)
        return z, z  # stateless: no history, Delta Z = 0
    if time_progress is not None:
        z = time_progress(batch.t_norm)
        z_prev = time_progress((batch.t_norm - 1.0 / cfg.mean_episode_length).clamp(min=0.0))
        return z, z_prev
    return batch.z, batch.z_prev


class JointWAM(nn.Module):
    """Joint video-action WAM with HPIM modulation.

    ::

        text c_i --Linear--+                          noisy future latents (F = N_f x S) --Linear + pos
        state ----Linear---+--> context (C tokens)                 |
        Z_t -----Linear----+    [video expert, sigma = 0]    [video expert, sigma_v]
        O_t latents -Linear+                 \\                 /
                                              [ MoT x N_blk: per-expert adaLN/QKV/out/FFN,
        noisy actions (H_a) --Linear + pos -->  ONE softmax over all keys, joint mask,
                     [action expert, sigma_a]   + log(beta^l + eps) on action -> future logits ]
                                                  |                         |
                                          video head -> v_vid         action head -> v_act
        HPIM: d_t from G_t = [phi_o(O_t latents); phi_L(c); Z_t; Z_t - Z_{t-1}] once per frame;
              omega^l from the layer's future hidden states and Z_t.
    """

    def __init__(
        self,
        cfg: WAMConfig,
        action_dim: int,
        state_dim: int,
        text_dim: int,
        progress_dim: int,
        progress_tokens: int,
        prev_action_dim: int | None = None,  # a_{t-1} in the dataset's units (joints when chunks are "ee")
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_dim, self.state_dim, self.text_dim = action_dim, state_dim, text_dim
        self.progress_dim, self.progress_tokens = progress_dim, progress_tokens
        self.latents = make_latent_encoder(cfg)
        s, c, d = self.latents.tokens_per_frame, self.latents.channels, cfg.dim
        self.tokens_per_frame = s
        self.latent_in = nn.Linear(c, d)
        self.frame_pos = nn.Parameter(torch.randn(1 + cfg.future_frames, 1, d) * 0.02)  # frame 0 = current
        if cfg.spatial_pos == "sincos":  # fixed, so a cube where no training cube was still gets its position
            self.register_buffer("spatial_pos", sincos_2d(*self.latents.token_grid, d)[None], persistent=False)
        else:
            self.spatial_pos = nn.Parameter(torch.randn(1, s, d) * 0.02)
        self.text_in = nn.Linear(text_dim, d)
        self.state_in = nn.Linear(state_dim, d) if cfg.use_state else None
        self.progress_in = nn.Linear(progress_dim, d) if cfg.progress_in_context else None
        self.keypoint_net = (
            SpatialSoftmaxKeypoints(self.latents.cell_channels, cfg.keypoints, cfg.keypoint_width)
            if cfg.keypoints
            else None
        )
        self.keypoint_in = nn.Linear(2 + cfg.keypoint_width, d) if cfg.keypoints else None
        self.keypoint_id = nn.Parameter(torch.randn(cfg.keypoints, d) * 0.02) if cfg.keypoints else None
        self.anchor_head = AnchorHead(text_dim, cfg.anchors, cfg.anchor_width) if cfg.anchors else None
        self.anchor_in = nn.Linear(5 + 3, d) if cfg.anchors else None
        self.anchor_id = nn.Parameter(torch.randn(cfg.anchors, d) * 0.02) if cfg.anchors else None
        if cfg.anchors:  # set by the trainer from the training anchors (anchors.anchor_statistics); in checkpoints
            self.register_buffer("anchor_height", torch.zeros(cfg.anchors))  # (K,) back-projection planes, m
            self.register_buffer("anchor_mean", torch.zeros(3))  # (3,) normalisation of the anchor positions
            self.register_buffer("anchor_std", torch.ones(3))
        self.frame_in = nn.Linear(3 + cfg.anchors, d) if cfg.anchor_frame else None
        if cfg.anchor_frame:  # set by the trainer from the data's normalisers (wam.train); in checkpoints
            # rows: normalisation of the action's position columns, of the state's end-effector position
            self.register_buffer("frame_mean", torch.zeros(2, 3))
            self.register_buffer("frame_std", torch.ones(2, 3))
            # the phase's threshold on the normalised gripper command (ee_actions.GRIPPER_COLUMN)
            self.register_buffer("phase_threshold", torch.zeros(()))
        self.action_in = nn.Linear(action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(cfg.action_horizon, d) * 0.02)
        self.mot = MoT(d, cfg.heads, cfg.ffn_mult, cfg.layers)
        self.video_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, c))
        self.action_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, action_dim))
        self.hpim = HPIM(cfg.hpim, cfg.layers, d, c, text_dim, progress_dim) if cfg.uses_hpim else None
        self.stateless, self.time_progress = progress_sources(
            cfg, c, prev_action_dim or action_dim, text_dim, progress_tokens, progress_dim
        )
        self.flow = RectifiedFlow(cfg.flow)

    # -- pieces -------------------------------------------------------------------------------

    def frame_latents(self, batch: WAMBatch) -> Tensor:
        """Latents (B, 1 + N_f, S, C) of O_t and its futures: the batch's cached ones, else encoded (frozen)."""
        if batch.latents is not None:
            return batch.latents
        with torch.no_grad():
            return self.latents.encode(torch.cat([batch.image[:, None], batch.future_images], dim=1))

    def progress(self, batch: WAMBatch, cur_latents: Tensor) -> tuple[Tensor, Tensor]:
        """(Z_t, Z_{t-1}) from the configured progress source."""
        return source_progress(self.cfg, self.stateless, self.time_progress, batch, cur_latents)

    def layout(self, text_len: int) -> Layout:
        cfg = self.cfg
        s = self.tokens_per_frame
        context = (
            text_len
            + (1 if cfg.use_state else 0)
            + (self.progress_tokens if cfg.progress_in_context else 0)
            + cfg.keypoints
            + cfg.anchors
            + (1 if cfg.anchor_frame else 0)
            + s
        )
        return Layout(context=context, current=s, future=cfg.future_frames * s, action=cfg.action_horizon)

    def allowed(self, layout: Layout, text_mask: Tensor) -> Tensor:
        """Per-row boolean mask (B, L, L): the joint mask minus padded text keys."""
        m = joint_mask(layout, self.cfg.action_sees_future, text_mask.device)  # (L, L)
        keys = torch.ones(text_mask.shape[0], layout.total, dtype=torch.bool, device=text_mask.device)
        keys[:, : text_mask.shape[1]] = text_mask.bool()
        return m[None] & keys[:, None, :]  # (B, L, L)

    def anchors(self, batch: WAMBatch) -> tuple[Tensor, Tensor] | None:
        """(heat-map logits (B, K, H W), positions (B, K, 2)) of the anchor head on O_t; None without one."""
        if self.anchor_head is None:
            return None
        return self.anchor_head(batch.image, batch.text, batch.text_mask)

    def anchor_inputs(self, uv: Tensor) -> Tensor:
        """(B, K, 2) image positions -> (B, K, 8) token inputs: their quadratic features and, with a camera, the
        normalised world position on each anchor's plane (zeros without one)."""
        feats = anchor_features(uv)  # (B, K, 5)
        if self.cfg.camera is None:
            return torch.cat([feats, feats.new_zeros(*feats.shape[:2], 3)], dim=-1)
        world = backproject(uv, self.cfg.camera, self.anchor_height)  # (B, K, 3)
        return torch.cat([feats, (world - self.anchor_mean) / self.anchor_std], dim=-1)

    def reference(self, uv: Tensor, phase: Tensor) -> Tensor:
        """wam.anchor_frame: the table position (B, 3) of the current phase's anchor, from image positions
        (B, K, 2) and phases (B,) (past the last anchor: the last one)."""
        assert self.cfg.camera is not None
        world = backproject(uv, self.cfg.camera, self.anchor_height)  # (B, K, 3)
        k = phase.long().clamp(0, self.cfg.anchors - 1)
        return world[torch.arange(world.shape[0], device=world.device), k]

    def reference_shift(self, ref: Tensor, action_dim: int) -> Tensor:
        """(B, 1, A) shift that takes normalised absolute actions to the anchor frame: (p - ref) / std in the
        position columns (normalised p is (p - mean) / std), 0 elsewhere."""
        shift = ref.new_zeros(ref.shape[0], 1, action_dim)
        shift[:, 0, :3] = (ref - self.frame_mean[0]) / self.frame_std[0]
        return shift

    def frame_token(self, batch: WAMBatch, ref: Tensor) -> Tensor:
        """(B, 1, D): the end effector's offset from the reference (the state's last 3 columns) and the phase."""
        assert self.frame_in is not None and batch.anchor_phase is not None
        ee = batch.state[:, -3:] * self.frame_std[1] + self.frame_mean[1]  # (B, 3) world, m
        phase = F.one_hot(batch.anchor_phase.long().clamp(0, self.cfg.anchors - 1), self.cfg.anchors)
        return self.frame_in(torch.cat([(ee - ref) / self.anchor_std, phase.to(ee.dtype)], dim=-1))[:, None]

    def context_tokens(
        self,
        batch: WAMBatch,
        cur_latents: Tensor,
        z: Tensor,
        anchor_uv: Tensor | None = None,
        ref: Tensor | None = None,
    ) -> Tensor:
        """The clean context (B, C, D); ``anchor_uv`` (B, K, 2), the anchor head's output when already computed;
        ``ref`` (B, 3) the anchor frame's origin (wam.anchor_frame)."""
        parts = [self.text_in(batch.text)]  # (B, M, D)
        if self.state_in is not None:
            parts.append(self.state_in(batch.state)[:, None])  # (B, 1, D)
        if self.progress_in is not None:
            parts.append(self.progress_in(z))  # (B, P, D)
        if self.keypoint_net is not None and self.keypoint_in is not None:
            keypoints = self.keypoint_net(self.latents.token_cells(cur_latents))  # (B, K, 2 + W)
            parts.append(self.keypoint_in(keypoints) + self.keypoint_id)  # (B, K, D)
        if self.anchor_in is not None and self.anchor_id is not None:
            if anchor_uv is None:
                out = self.anchors(batch)
                assert out is not None
                anchor_uv = out[1]
            # the positions only, without gradient: the head learns from its own heat-map loss
            parts.append(self.anchor_in(self.anchor_inputs(anchor_uv.detach())) + self.anchor_id)  # (B, K, D)
        if self.frame_in is not None:
            if ref is None:
                raise ValueError("wam.anchor_frame: the context needs the reference position")
            parts.append(self.frame_token(batch, ref))  # (B, 1, D)
        parts.append(self.latent_in(cur_latents) + self.frame_pos[0] + self.spatial_pos)  # (B, S, D)
        return torch.cat(parts, dim=1)  # (B, C, D)

    def gate(self, batch: WAMBatch, cur_latents: Tensor, z: Tensor, z_prev: Tensor) -> tuple[Tensor, Tensor | None]:
        """d_t (B,) and its logit (None when fixed or without HPIM); once per frame."""
        if self.hpim is None:
            return torch.zeros(z.shape[0], device=z.device), None
        logit = self.hpim.gate_logit(cur_latents, batch.text, batch.text_mask, z, z_prev)
        return self.hpim.gate_from_logit(logit, z.shape[0], z.device), logit

    def velocities(
        self,
        context: Tensor,
        noisy_future: Tensor,
        noisy_actions: Tensor,
        sigma_v: Tensor,
        sigma_a: Tensor,
        layout: Layout,
        allowed: Tensor,
        z: Tensor,
        d: Tensor,
        return_weights: bool = False,
        record: dict[str, list[Tensor]] | None = None,
        cache: ContextCache | None = None,
        modulate: bool = True,
        mods: list[StepModulations] | None = None,
    ) -> tuple[Tensor, Tensor, list[Tensor]]:
        """One network evaluation: noisy future latents (B, F, C) and actions (B, H_a, A) -> velocities.

        With ``cache`` (``context_cache``) the context rows are not recomputed (no attention weights then), and
        ``mods`` (``MoT.step_modulations`` at this step's flow time, one for the batch) is needed instead of the
        flow-time embedding of ``sigma_v`` and ``sigma_a``; ``modulate=False`` drops HPIM's bias (the mask alone),
        for the attention analysis."""
        if cache is not None and mods is None:
            raise ValueError("velocities with a context cache needs mods (MoT.step_modulations at this flow time)")
        b, s, nf = context.shape[0], self.tokens_per_frame, self.cfg.future_frames
        fut = self.latent_in(noisy_future).reshape(b, nf, s, -1) + self.frame_pos[1:] + self.spatial_pos
        h_future = fut.reshape(b, nf * s, -1)  # (B, F, D)
        h_action = self.action_in(noisy_actions) + self.action_pos  # (B, H_a, D)
        hpim, cfg = self.hpim, self.cfg.hpim

        # with the cache only the future and action rows are computed: their block of the mask is the base
        base = None if cache is None else cache.row_bias
        rows = layout.action_rows if cache is None else slice(layout.future, layout.future + layout.action)

        def bias_fn(layer: int, h_future: Tensor) -> Tensor:
            if hpim is None or not modulate:
                return modulation_bias(allowed, None, rows, layout.future_cols, base=base)
            omega = hpim.omega(layer, h_future, z, None if cache is None else cache.progress_kv)  # (B, F)
            if record is not None:
                record.setdefault("omega", []).append(omega.detach())
            log_beta = torch.log(hpim.beta(layer, omega, d) + cfg.eps)  # (B, F)
            log_eta = torch.log(hpim.eta[layer] + cfg.eps).expand(b)
            return modulation_bias(
                allowed, log_beta, rows, layout.future_cols, layout.current_cols, cfg.path, log_eta, base=base
            )

        if cache is not None:
            assert mods is not None
            h_future, h_action = self.mot.forward_cached(h_future, h_action, bias_fn, cache, mods)
            return self.video_head(h_future), self.action_head(h_action), []
        h_video = torch.cat([context, h_future], dim=1)  # (B, C + F, D)
        sig_v = torch.stack([sigma_v.new_zeros(b), sigma_v], dim=1)  # (B, 2): clean context, noisy future
        h_video, h_action, weights = self.mot(h_video, h_action, sig_v, sigma_a, layout, bias_fn, return_weights)
        v_vid = self.video_head(h_video[:, layout.future_cols])  # (B, F, C)
        v_act = self.action_head(h_action)  # (B, H_a, A)
        return v_vid, v_act, weights

    def context_cache(self, context: Tensor, layout: Layout, allowed: Tensor, z: Tensor | None = None) -> ContextCache:
        """The context's keys and values at every layer, for the Euler steps of one chunk (and, given Z_t,
        those of Z_t in HPIM's relevance branches)."""
        ctx = layout.context_cols
        bias = mask_bias(allowed)  # (B or 1, 1, L, L): the mask alone
        cache = self.mot.cache_context(context, bias[:, :, ctx, ctx])
        cache.row_bias = bias[:, :, layout.context :]  # (B or 1, 1, F + H_a, L)
        if z is not None and self.hpim is not None:
            cache.progress_kv = self.hpim.progress_kv(z)
        return cache

    # -- training -----------------------------------------------------------------------------

    def draw_noise(self, batch: int, action_dim: int, device: torch.device, generator: torch.Generator | None = None):
        """Flow times and noise of ``batch`` rows (a trainer draws the global batch's and slices it per rank)."""
        f = self.cfg.future_frames * self.tokens_per_frame
        return FlowNoise(
            sigma_v=self.flow.sample_sigma(batch, device, generator),
            sigma_a=self.flow.sample_sigma(batch, device, generator),
            eps_v=torch.randn(batch, f, self.latents.channels, device=device, generator=generator),
            eps_a=torch.randn(batch, self.cfg.action_horizon, action_dim, device=device, generator=generator),
        )

    def forward(
        self,
        batch: WAMBatch,
        generator: torch.Generator | None = None,
        noise: FlowNoise | None = None,
        masked_mean: MaskedMean = local_masked_mean,
    ) -> WAMOutput:
        """L_act + lambda_vid L_vid + lambda_gate L_gate on one batch of frames.

        ``noise`` (default: drawn from ``generator``) fixes the flow times and noise;
        ``masked_mean(values, keep)`` averages every loss over the kept frames (a trainer on
        several processes passes the global-batch mean).
        """
        b, dev = batch.image.shape[0], batch.image.device
        frames = self.frame_latents(batch)  # (B, 1 + N_f, S, C)
        cur = frames[:, 0]  # (B, S, C)
        fut = frames[:, 1:].reshape(b, -1, frames.shape[-1])  # (B, F, C)
        fut_valid = batch.future_valid[:, :, None].expand(-1, -1, self.tokens_per_frame).reshape(b, -1)  # (B, F)
        z, z_prev = self.progress(batch, cur)
        d, logit = self.gate(batch, cur, z, z_prev)
        layout = self.layout(batch.text.shape[1])
        allowed = self.allowed(layout, batch.text_mask)
        anchors = self.anchors(batch)
        actions, ref = batch.actions, None
        if self.cfg.anchor_frame:  # the recorded anchors' positions (the head's are its own loss's business)
            if batch.anchor_uv is None or batch.anchor_phase is None:
                raise ValueError("wam.anchor_frame: the training batch needs anchor_uv and anchor_phase")
            ref = self.reference(batch.anchor_uv, batch.anchor_phase)  # (B, 3)
            actions = actions - self.reference_shift(ref, actions.shape[-1])  # (B, H_a, A) in the anchor frame
        context = self.context_tokens(batch, cur, z, None if anchors is None else anchors[1], ref)

        noise = noise or self.draw_noise(b, actions.shape[-1], dev, generator)
        sigma_v, sigma_a, eps_v, eps_a = noise.sigma_v, noise.sigma_a, noise.eps_v, noise.eps_a
        noisy_v = self.flow.noise(fut, eps_v, sigma_v)
        noisy_a = self.flow.noise(actions, eps_a, sigma_a)
        v_vid, v_act, _ = self.velocities(context, noisy_v, noisy_a, sigma_v, sigma_a, layout, allowed, z, d)
        parts = {
            "act": masked_mean(squared_error(v_act, self.flow.target(actions, eps_a)), batch.action_valid),
            "vid": masked_mean(squared_error(v_vid, self.flow.target(fut, eps_v)), fut_valid),
        }
        if anchors is not None and batch.anchor_uv is not None and batch.anchor_valid is not None:
            ce = anchor_loss(anchors[0], tuple(batch.image.shape[-2:]), batch.anchor_uv, batch.anchor_valid,
                             self.cfg.anchor_sigma)  # fmt: skip
            parts["anchor"] = masked_mean(ce, batch.anchor_valid.any(dim=-1))
        return wam_objective(self.cfg, parts, d, logit, batch, masked_mean)

    # -- sampling -----------------------------------------------------------------------------

    def sampling_context(
        self, batch: WAMBatch, anchor_uv: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Layout, Tensor, Tensor, Tensor | None]:
        """What every Euler step of a chunk shares: Z_t, d_t (B,), the token layout and its attention mask,
        the context tokens and, with wam.anchor_frame, the reference position (B, 3) of the chunk's frame."""
        cur = batch.latents[:, 0] if batch.latents is not None else self.latents.encode(batch.image[:, None])[:, 0]
        z, z_prev = self.progress(batch, cur)  # cur: (B, S, C)
        d, _ = self.gate(batch, cur, z, z_prev)  # once per frame, shared by every Euler step
        layout = self.layout(batch.text.shape[1])
        allowed = self.allowed(layout, batch.text_mask)
        if anchor_uv is None and self.anchor_head is not None:
            found = self.anchors(batch)
            anchor_uv = None if found is None else found[1]  # (B, K, 2)
        ref = None
        if self.cfg.anchor_frame:
            assert anchor_uv is not None
            if batch.anchor_phase is None:
                raise ValueError("wam.anchor_frame: sampling needs the batch's anchor_phase")
            ref = self.reference(anchor_uv, batch.anchor_phase)  # (B, 3)
        return z, d, layout, allowed, self.context_tokens(batch, cur, z, anchor_uv, ref), ref

    @torch.no_grad()
    def sample(
        self,
        batch: WAMBatch,
        generator: torch.Generator | None = None,
        record: dict[str, list[Tensor]] | None = None,
        kv_cache: bool = True,
        perturb_future: Callable[[Tensor], Tensor] | None = None,
        anchor_uv: Tensor | None = None,
        action_prefix: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Euler sampling of both streams from noise: actions (B, H_a, A), future latents (B, F, C), d_t (B,).

        ``record``, if given, collects omega of every layer and step (``record["omega"]``). With ``kv_cache``
        the context's keys and values are computed once for all Euler steps (the same result, within float
        rounding: the clean context attends to itself alone). ``perturb_future`` (the "does imagination
        help" analysis) rewrites the future latents (B, F, C) the actions attend to before every step.
        ``anchor_uv`` (B, K, 2) replaces the anchor head's positions (a policy that keeps the first frame's).
        ``action_prefix`` (B, L, A), normalised absolute actions, fixes the chunk's first L actions (those a
        robot executes from its previous chunk while this one is sampled): before every Euler step they are
        put on their noise path, (1 - sigma) prefix + sigma eps with this sample's own eps, so the rest of
        the chunk is denoised to continue them, and the result starts with them exactly (inpainting, as
        real-time chunking does for asynchronous execution; not in the paper).
        """
        b, dev = batch.image.shape[0], batch.image.device
        z, d, layout, allowed, context, ref = self.sampling_context(batch, anchor_uv)
        x_v = torch.randn(b, layout.future, self.latents.channels, device=dev, generator=generator)
        x_a = torch.randn(b, self.cfg.action_horizon, self.action_dim, device=dev, generator=generator)
        cache = self.context_cache(context, layout, allowed, z) if kv_cache else None
        known = None
        if action_prefix is not None:
            if action_prefix.shape[0] != b or action_prefix.shape[2] != self.action_dim:
                shape = tuple(action_prefix.shape)
                raise ValueError(f"action_prefix must be (B={b}, L, A={self.action_dim}), got {shape}")
            if not 0 < action_prefix.shape[1] < self.cfg.action_horizon:
                raise ValueError(
                    f"action_prefix length {action_prefix.shape[1]} must be in [1, H_a = {self.cfg.action_horizon})"
                )
            known = action_prefix.to(x_a.dtype)
            if ref is not None:
                known = known - self.reference_shift(ref, x_a.shape[-1])  # into the anchor frame the chunk is in
            eps_known = x_a[:, : known.shape[1]].clone()  # (B, L, A) this sample's noise of the fixed rows
        sigmas, deltas = self.flow.grid(dev)
        step_mods = self.mot.step_modulations(sigmas, sigmas) if cache is not None else None  # S x layers
        for i, (sigma, delta) in enumerate(zip(sigmas, deltas, strict=True)):
            s = sigma.expand(b)
            if known is not None:
                x_a[:, : known.shape[1]] = (1.0 - sigma) * known + sigma * eps_known
            if perturb_future is not None:
                x_v = perturb_future(x_v)
            mods = None if step_mods is None else step_mods[i]
            v_vid, v_act, _ = self.velocities(context, x_v, x_a, s, s, layout, allowed, z, d, record=record,
                                              cache=cache, mods=mods)  # fmt: skip
            x_v = self.flow.step(x_v, v_vid, delta)
            x_a = self.flow.step(x_a, v_act, delta)
        if known is not None:
            x_a[:, : known.shape[1]] = known
        if ref is not None:
            x_a = x_a + self.reference_shift(ref, x_a.shape[-1])  # back to normalised absolute targets
        return x_a, x_v, d


def wam_objective(
    cfg: WAMConfig,
    parts: dict[str, Tensor],
    d: Tensor,
    logit: Tensor | None,
    batch: WAMBatch,
    masked_mean: MaskedMean = local_masked_mean,
) -> WAMOutput:
    """L_act + lambda_vid L_vid (+ lambda_gate L_gate on valid frames) (eq:hpim_training_objective).

    ``parts`` holds "act" and "vid"; "gate" is added when the gate is learned (``logit``), and enters
    the loss unless gate supervision is switched off.
    """
    loss = parts["act"] + cfg.lambda_vid * parts["vid"]
    if "anchor" in parts:
        loss = loss + cfg.lambda_anchor * parts["anchor"]
    if logit is not None:
        parts["gate"] = gate_loss(logit, batch.gate_target, batch.gate_valid, masked_mean)
        if cfg.hpim.gate_supervision:
            loss = loss + cfg.hpim.lambda_gate * parts["gate"]
    return WAMOutput(loss=loss, parts=parts, gate=d, gate_logit=logit)


def gate_loss(logit: Tensor, target: Tensor, valid: Tensor, masked_mean: MaskedMean = local_masked_mean) -> Tensor:
    """L_gate: binary cross-entropy of d_t = sigmoid(logit) against y^d over valid frames only (eq:hpim_gate_loss)."""
    bce = F.binary_cross_entropy_with_logits(logit, target.to(logit.dtype), reduction="none")  # (B,)
    return masked_mean(bce, valid)
