"""The joint WAM with HPIM on the Fast-WAM backbone (``backbone = "fastwam"``), the small ``JointWAM``'s interface.

``FastJointWAM`` takes the same ``WAMBatch`` and returns the same ``WAMOutput`` / samples as
``prowam_model.wam.JointWAM``, so ``ProWAM(progress, FastJointWAM(...))`` trains, samples and
evaluates through the same code. Underneath is ``FastWAMBackbone`` (LeRobot's Fast-WAM, joint
mask, SS-DTPE tokens in the context) with HPIM's bias ``lambda l, h: hpim.log_beta(l, h, z, d)``::

    O_t, future pixel frames (1 + 4 N_f) --Wan VAE (or PooledPixelVAE)--> 1 + N_f latent frames
    text c_i --Linear--> context (+ state token, + Z_t tokens)     [FastWAMBackbone]
    HPIM: d_t from G_t = [phi_o(current latents); phi_L(c); Z_t; Z_t - Z_{t-1}], once per frame;
          omega^l from layer l's future video states and Z_t -> log(beta^l + eps) on action -> future logits

Differences from the small backbone: the future frames are pixel frames (4 per latent frame, at
``frame_stride / 4``), flow matching is LeRobot's (its shifts and loss weights in
``FastWAMBackboneConfig``, Euler steps ``num_inference_steps``), the training noise is drawn from
torch's global RNG (LeRobot's code; the ``generator`` argument seeds sampling only). The ablation
switches are the small backbone's: every ``wam.progress_source`` (the "stateless" stand-in reads
the current frame's VAE latent tokens) and every ``hpim.path`` (``fastwam_backbone.Modulation``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig, Modulation, build_fastwam_backbone
from prowam_model.wam.hpim import HPIM
from prowam_model.wam.joint_wam import (
    WAMBatch,
    WAMConfig,
    WAMOutput,
    progress_sources,
    source_progress,
    wam_objective,
)


def backbone_config(
    cfg: WAMConfig, fastwam: FastWAMBackboneConfig, action_dim: int, state_dim: int, progress_dim: int
) -> FastWAMBackboneConfig:
    """``fastwam`` with its task fields taken from the WAM config and the data."""
    return dataclasses.replace(
        fastwam,
        action_dim=action_dim,
        action_horizon=cfg.action_horizon,
        num_video_frames=1 + 4 * cfg.future_frames,  # Wan's VAE: 4 pixel frames per latent frame
        proprio_dim=state_dim if cfg.use_state else None,
        progress_dim=progress_dim if cfg.progress_in_context else None,
        variant="action_only" if cfg.variant == "action_only" else "joint",
    )


class FastJointWAM(nn.Module):
    """``JointWAM``'s interface (``forward``, ``sample``) on ``FastWAMBackbone`` + HPIM."""

    def __init__(
        self,
        cfg: WAMConfig,
        fastwam: FastWAMBackboneConfig,
        action_dim: int,
        state_dim: int,
        text_dim: int,
        progress_dim: int,
        progress_tokens: int,
        prev_action_dim: int | None = None,  # a_{t-1} in the dataset's units (joints when chunks are "ee")
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.fcfg = backbone_config(cfg, fastwam, action_dim, state_dim, progress_dim)
        self.action_dim, self.state_dim, self.text_dim = action_dim, state_dim, text_dim
        self.progress_dim, self.progress_tokens = progress_dim, progress_tokens
        self.backbone = build_fastwam_backbone(self.fcfg)
        # the instruction's token features (SS-DTPE's text encoder) -> the backbone's context width
        self.text_in = nn.Linear(text_dim, self.fcfg.text_dim).to(self.backbone.device)
        f = self.fcfg
        self.hpim = (
            HPIM(cfg.hpim, f.num_layers, f.video_hidden_dim, f.latent_dim, text_dim, progress_dim)
            if cfg.uses_hpim
            else None
        )  # video_dim = the video expert's width, obs_dim = the VAE's latent channels
        if self.hpim is not None:
            self.hpim.to(self.backbone.device)
        # the "stateless" / "time_only" stand-ins for SS-DTPE's Z_t (None with ss_dtpe)
        self.stateless, self.time_progress = progress_sources(
            cfg, f.latent_dim, prev_action_dim or action_dim, text_dim, progress_tokens, progress_dim
        )
        for module in (self.stateless, self.time_progress):
            if module is not None:
                module.to(self.backbone.device)

    # -- pieces -------------------------------------------------------------------------------

    def _frames(self, frames: Tensor) -> Tensor:
        """(B, T, 3, H, W) in [0, 1] -> (B, 3, T, H', W') at the backbone's image size."""
        b, t = frames.shape[:2]
        size = tuple(self.fcfg.image_size)
        if tuple(frames.shape[-2:]) != size:
            frames = F.interpolate(frames.flatten(0, 1), size=size, mode="bilinear", antialias=True,
                                   align_corners=False).unflatten(0, (b, t))  # fmt: skip
        return frames.transpose(1, 2)  # (B, 3, T, H', W')

    def current_tokens(self, image: Tensor) -> Tensor:
        """Current-frame latent tokens for phi_o: (B, 3, H, W) -> (B, h w, z)."""
        latents = self.backbone.encode_frames(self._frames(image[:, None]))  # (B, z, 1, h, w)
        return latents.flatten(2).transpose(1, 2).float()  # (B, h w, z)

    def progress(self, batch: WAMBatch, cur_tokens: Tensor) -> tuple[Tensor, Tensor]:
        """(Z_t, Z_{t-1}) (B, P, D_p) from ``wam.progress_source``."""
        return source_progress(self.cfg, self.stateless, self.time_progress, batch, cur_tokens)

    def gate(self, batch: WAMBatch, cur_tokens: Tensor, z: Tensor, z_prev: Tensor) -> tuple[Tensor, Tensor | None]:
        """d_t (B,) and its logit (None when fixed or without HPIM); once per frame."""
        if self.hpim is None:
            return torch.zeros(z.shape[0], device=z.device), None
        logit = self.hpim.gate_logit(cur_tokens, batch.text, batch.text_mask, z, z_prev)
        return self.hpim.gate_from_logit(logit, z.shape[0], z.device), logit

    def future_bias(self, z: Tensor, d: Tensor, record: dict[str, list[Tensor]] | None = None) -> Modulation | None:
        """HPIM's per-layer bias, log(beta^l + eps) (B, F), on ``hpim.path``; None without HPIM."""
        hpim = self.hpim
        if hpim is None:
            return None

        def bias(layer: int, h_future: Tensor) -> Tensor:
            omega = hpim.omega(layer, h_future.float(), z)  # (B, F)
            if record is not None:
                record.setdefault("omega", []).append(omega.detach())
            return torch.log(hpim.beta(layer, omega, d) + hpim.cfg.eps)

        def current(layer: int) -> Tensor:  # action_visual: omega = 1 on the current frame's keys
            return torch.log(hpim.eta[layer] + hpim.cfg.eps).expand(z.shape[0])  # (B,)

        path = hpim.cfg.path
        return Modulation(bias, path, current if path == "action_visual" else None)

    def _context(self, batch: WAMBatch) -> tuple[Tensor, Tensor]:
        return self.text_in(batch.text), batch.text_mask  # (B, M, D_ctx), (B, M)

    # -- training -----------------------------------------------------------------------------

    def forward(self, batch: WAMBatch, generator: torch.Generator | None = None) -> WAMOutput:
        """L_act + lambda_vid L_vid + lambda_gate L_gate through ``FastWAMBackbone.losses``."""
        n_video = self.fcfg.num_video_frames
        if batch.future_images.shape[1] != n_video - 1:
            raise ValueError(
                f"backbone 'fastwam' needs {n_video - 1} future pixel frames per row (4 x wam.future_frames), "
                f"got {batch.future_images.shape[1]}"
            )
        frames = torch.cat([batch.image[:, None], batch.future_images], dim=1)  # (B, T, 3, H, W)
        valid = torch.cat([torch.ones_like(batch.future_valid[:, :1]), batch.future_valid], dim=1)  # (B, T)
        context, context_mask = self._context(batch)
        sample: dict[str, Any] = {
            "video": self._frames(frames),  # (B, 3, T, H', W')
            "action": batch.actions,
            "action_is_pad": ~batch.action_valid,
            "image_is_pad": ~valid,
            "context": context,
            "context_mask": context_mask,
        }
        if self.cfg.use_state:
            sample["proprio"] = batch.state[:, None]  # (B, 1, D_s): LeRobot reads row 0
        cur = self.current_tokens(batch.image)  # (B, h w, z)
        z, z_prev = self.progress(batch, cur)
        if self.cfg.progress_in_context:
            sample["progress"] = z  # (B, P, D_p): appended to the text context
        d, logit = self.gate(batch, cur, z, z_prev)
        out = self.backbone.losses(sample, future_bias=self.future_bias(z, d))
        return wam_objective(self.cfg, {"act": out["loss_act"], "vid": out["loss_vid"]}, d, logit, batch)

    # -- sampling -----------------------------------------------------------------------------

    @torch.no_grad()
    def sample(
        self, batch: WAMBatch, generator: torch.Generator | None = None, record: dict[str, list[Tensor]] | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One chunk by ``FastWAMBackbone.infer_chunk``: actions (B, H_a, A), future latents (B, F, z), d_t (B,).

        The noise seed is drawn from ``generator``; ``record["omega"]`` collects omega of every layer and step.
        """
        seed = None
        if generator is not None:
            seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator, device=generator.device))
        cur = self.current_tokens(batch.image)  # (B, h w, z)
        z, z_prev = self.progress(batch, cur)
        d, _ = self.gate(batch, cur, z, z_prev)
        context, context_mask = self._context(batch)
        out = self.backbone.infer_chunk(
            self._frames(batch.image[:, None])[:, :, 0],  # (B, 3, H', W')
            context,
            context_mask,
            action_horizon=self.fcfg.action_horizon,
            num_video_frames=self.fcfg.num_video_frames,
            progress=z if self.cfg.progress_in_context else None,
            proprio=batch.state if self.cfg.use_state else None,
            future_bias=self.future_bias(z, d, record),
            num_inference_steps=self.fcfg.num_inference_steps,
            seed=seed,
        )
        future = out["video_latents"][:, :, 1:]  # (B, z, N_f, h, w)
        latents = future.permute(0, 2, 3, 4, 1).flatten(1, 3)  # (B, F, z)
        return out["action"], latents, d
