"""The ``prowam`` LeRobot policy config: ``lerobot-train --policy.type=prowam --policy.progress_checkpoint=RUN1``.

Every hyper-parameter of the joint WAM is the nested ``wam`` (``prowam_model.wam.WAMConfig``,
``--policy.wam.layers=4 --policy.wam.hpim.lambda_gate=0.05 ...``); the Fast-WAM backbone's is the
nested ``fastwam`` (``prowam_model.fastwam_backbone.FastWAMBackboneConfig``), used when
``backbone = "fastwam"``. The frozen SS-DTPE comes from the stage-1 run ``progress_checkpoint``;
its config is copied into ``progress_config`` when the policy is built, so a saved checkpoint
rebuilds the whole ProWAM without the stage-1 run (its weights are in ``model.safetensors``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig

from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig
from prowam_model.wam.joint_wam import WAMConfig

BACKBONES = ("small", "fastwam")  # the small MoT of prowam_model.wam.joint_wam / LeRobot's Fast-WAM with HPIM's bias


@PreTrainedConfig.register_subclass("prowam")
@dataclass
class ProWAMConfig(PreTrainedConfig):
    """ProWAM (frozen SS-DTPE + joint WAM with HPIM) as a LeRobot policy.

    Args:
        progress_checkpoint: the SS-DTPE stage-1 run (``prowam train --stage progress``) or one of its
            checkpoint folders. Required to build a fresh policy.
        progress_config: the stage-1 run's config.json, filled in when the policy is built (do not set).
        image_key: the camera O_t is read from; default the stage-1 run's, else the first
            ``observation.images.*`` feature.
        dataset_root: the labeled dataset whose episodes the frozen SS-DTPE is run over (Z_t, once per
            episode from t = 0) for training. Set to the training dataset's root when ``make_policy``
            passes its ``dataset_meta`` (lerobot-train does); read only by a policy built without it.
        n_action_steps: actions executed from one sampled chunk before the WAM samples the next
            (SS-DTPE is still updated at every ``select_action`` call); default H_a / 2.
        inference_seed: seed of the sampling noise after each ``reset()``.
        backbone: "small" (default) or "fastwam".
        wam: the joint WAM and HPIM (``WAMConfig``); its ``mean_episode_length`` is set from the dataset
            when the policy is built. With ``wam.latent = "autoencoder"`` the frozen autoencoder is fitted
            at the first training step on the stage-1 run's training episodes (as ``prowam train --stage
            wam`` does) and saved with the weights.
        fastwam: the Fast-WAM backbone (``backbone = "fastwam"``); its task fields (action_dim,
            action_horizon, num_video_frames, proprio_dim, progress_dim) are set from ``wam`` and the
            features when the policy is built.
    """

    # Stage 1 (the frozen SS-DTPE).
    progress_checkpoint: str | None = None
    progress_config: dict[str, Any] | None = None

    # Inputs.
    image_key: str | None = None
    dataset_root: str | None = None
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # O_t stays in [0, 1], as in stage 2
            "STATE": NormalizationMode.MEAN_STD,  # meta/stats.json, as prowam train --stage wam
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    # Inference.
    n_action_steps: int | None = None
    inference_seed: int = 0

    # Architecture.
    backbone: str = "small"
    wam: WAMConfig = field(default_factory=WAMConfig)
    fastwam: FastWAMBackboneConfig = field(default_factory=FastWAMBackboneConfig)

    # Training preset (paper: AdamW, lr 1e-4, weight decay 1e-2, cosine schedule, clipping at 1.0).
    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 1e-2
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 50
    scheduler_decay_steps: int = 30_000  # LeRobot shortens the schedule to --steps when that is fewer
    scheduler_decay_lr: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backbone not in BACKBONES:
            raise ValueError(f"policy.backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.n_action_steps is None:
            self.n_action_steps = max(1, self.wam.action_horizon // 2)  # as prowam_model.policy.ProWAMPolicy
        if not 1 <= self.n_action_steps <= self.wam.action_horizon:
            raise ValueError(
                f"policy.n_action_steps ({self.n_action_steps}) must be in [1, wam.action_horizon = "
                f"{self.wam.action_horizon}]"
            )
        if self.n_obs_steps != 1:
            raise ValueError(f"policy.n_obs_steps must be 1 (SS-DTPE carries the history), got {self.n_obs_steps}")
        if self.wam.action_space != "joint" or self.wam.anchors:
            raise ValueError(
                f"policy.wam.action_space = {self.wam.action_space!r} and policy.wam.anchors = {self.wam.anchors}: "
                "end-effector chunks and anchor heads are trained by `prowam train` and rolled out by "
                "`prowam eval --env` only (LeRobot's dataloader has no anchor targets and its envs no IK); "
                "use action_space = 'joint' and anchors = 0 here"
            )
        if self.backbone == "fastwam":
            if self.wam.frame_stride % 4:
                raise ValueError(
                    f"backbone 'fastwam' reads 4 pixel frames per latent frame: wam.frame_stride "
                    f"({self.wam.frame_stride}) must be a multiple of 4"
                )
            transitions = 4 * self.wam.future_frames
            if self.wam.action_horizon % transitions:
                raise ValueError(
                    f"backbone 'fastwam': wam.action_horizon ({self.wam.action_horizon}) must be a multiple of "
                    f"4 x wam.future_frames ({transitions}) pixel-frame transitions"
                )

    # -- what LeRobot's dataloader delivers -----------------------------------------------------

    @property
    def pixel_stride(self) -> int:
        """Dataset frames between the pixel frames fed to the backbone's video encoder."""
        return self.wam.frame_stride if self.backbone == "small" else self.wam.frame_stride // 4

    @property
    def video_frames(self) -> int:
        """Pixel frames per sample, the current one first: 1 + N_f (small), 1 + 4 N_f (fastwam, Wan's 4x)."""
        return 1 + self.wam.future_frames * (1 if self.backbone == "small" else 4)

    @property
    def observation_delta_indices(self) -> list[int]:
        """O_t and its future frames t + k * stride (every ``observation.*`` key gets them; we read row 0
        of the others)."""
        return [k * self.pixel_stride for k in range(self.video_frames)]

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.wam.action_horizon))  # a_t .. a_{t+H_a-1}

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
        )

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("policy 'prowam' needs a camera feature (observation.images.<cam>) among the inputs")
        if self.image_key is not None and self.image_key not in self.image_features:
            cams = ", ".join(self.image_features)
            raise ValueError(f"policy.image_key {self.image_key!r} is not an input feature (cameras: {cams})")
        if self.wam.use_state and self.robot_state_feature is None:
            raise ValueError("policy 'prowam' with wam.use_state needs an observation.state input feature")
        if self.action_feature is None:
            raise ValueError("policy 'prowam' needs an 'action' output feature")

    @property
    def camera_key(self) -> str:
        """``image_key``, else the first camera feature."""
        return self.image_key or next(iter(self.image_features))
