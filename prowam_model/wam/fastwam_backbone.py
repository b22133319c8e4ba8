"""The paper-scale ProWAM backbone: LeRobot's Fast-WAM (joint variant) with HPIM's attention bias.

ProWAM is built on the joint variant of Fast-WAM (paper Sec. "Implementation Details"): the
Wan2.2-5B video DiT, its VAE and umT5 text encoder, and a 1B action expert, organised as a
Mixture-of-Transformers with one shared attention per layer. LeRobot 0.6.1 ships that model in
``lerobot.policies.fastwam``; this module reuses it rather than copying it:

- ``BiasedMoTLayer(MoTLayer)`` lets LeRobot's joint mixed attention take a float mask (one per
  sample, 0 allowed / -inf masked / log(beta + eps) on action-query -> future-key logits);
  everything else (expert projections, RoPE, cross-attention, FFN, checkpointing) is LeRobot's.
- ``ProWAMMoT(MoT)`` calls the per-layer bias callback with the video expert's future-token
  states at each layer's input and hands that layer its float mask.
- ``FastWAMBackbone(FastWAM)`` opens the action -> future-latent attention (LeRobot's
  ``_build_mot_attention_mask`` lets actions see the first frame only: our "action-only"
  variant), appends SS-DTPE's progress tokens to the text context (as LeRobot appends its
  proprio token), and runs LeRobot's flow-matching losses and schedulers with the bias threaded
  through: ``losses`` (L_act, L_vid) and ``infer_chunk`` (joint Euler sampling).
- ``CurrentFrameCache``: at inference the current frame's rows and the context's cross-attention
  keys and values are computed once per chunk (``ProWAMMoT.prefill_current``), and each Euler
  step computes only the future and action rows (``ProWAMMoT.forward_cached``).

Sequence of one MoT layer (B samples, video expert first, as LeRobot concatenates them)::

        video expert (Wan DiT block)                 action expert (ActionDiT block)
    [ current frame | future latents (F) ]        [ action tokens (H_a) ]
      q k v (RoPE 3D)                               q k v (RoPE 1D)
           \\___________________ one softmax over all keys ___________________/
    rows \\ cols     current     future                       actions
    current          yes         no   (first-frame-causal)    no
    future           yes         yes                          no  (video never sees actions)
    actions          yes         yes + log(beta_l + eps)      yes (joint; "no" = action-only)
           then per expert: output proj, text cross-attention, FFN (LeRobot's MoTLayer)

``future_bias(l, h_future)`` receives layer l's input video states of the future tokens
(B, F, D_video), F = future latent frames x spatial tokens, and returns log(beta + eps) (B, F);
ProWAM passes ``lambda l, h: hpim.log_beta(l, h, z, d)``. A ``Modulation`` wraps it with HPIM's
path (``hpim.path``): ``"action_future"`` (the table above), ``"all_future"`` (the bias on every
row that may see the future keys: future video rows too) or ``"action_visual"`` (also
log(eta_l + eps) on action -> current-frame logits).

Weights come from local folders only (``FastWAMBackboneConfig``): LeRobot's
``lerobot/fastwam_base`` checkpoint (both experts), the ``Wan-AI/Wan2.2-TI2V-5B-Diffusers``
snapshot (``vae/`` and ``text_encoder/``, what LeRobot loads them from) and the
``google/umt5-xxl`` tokenizer. ``FastWAMBackboneConfig.tiny()`` is a randomly initialised
2-layer model with ``PooledPixelVAE`` that trains on a CPU in seconds.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.fastwam.configuration_fastwam import default_action_dit_config, default_video_dit_config
from lerobot.policies.fastwam.wan.modular import ActionDiT, FastWAM, MoT, MoTLayer, _apply_block_norm
from lerobot.policies.fastwam.wan.video_dit import WanVideoDiT, fastwam_masked_attention, modulate
from torch import Tensor, nn

from prowam_data.tomlconfig import from_table, to_table
from prowam_model.wam.hpim import PATHS, modulation_bias

logger = logging.getLogger(__name__)

FutureBias = Callable[[int, Tensor], Tensor]  # (layer l, h_future (B, F, D_video)) -> log(beta + eps) (B, F)

VARIANTS = ("joint", "action_only")  # action -> future open / closed
VAES = ("pooled", "wan22")  # parameter-free stand-in / Wan2.2 VAE through diffusers
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class WeightsNotFoundError(FileNotFoundError):
    """A pretrained component was asked for but its local folder or file is not there."""


# ---------------------------------------------------------------------------------------------
# Attention with a per-sample float bias
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Modulation:
    """HPIM's bias with its path: ``future(l, h_future)`` -> log(beta^l + eps) (B, F) on the future keys
    (of the action rows, or of every row with ``path = "all_future"``); with ``path = "action_visual"``
    also ``current(l)`` -> log(eta_l + eps) (B,) on the action -> current-frame logits."""

    future: FutureBias
    path: str = "action_future"  # one of PATHS
    current: Callable[[int], Tensor] | None = None

    def __post_init__(self) -> None:
        if self.path not in PATHS:
            raise ValueError(f"Modulation.path must be one of {PATHS}, got {self.path!r}")
        if (self.path == "action_visual") != (self.current is not None):
            raise ValueError(
                f"Modulation.current is needed with path 'action_visual' and only then, got path {self.path!r} "
                f"and current {'set' if self.current is not None else 'None'}"
            )


def future_bias_mask(
    allowed: Tensor,
    log_beta: Tensor,
    action_rows: slice,
    future_cols: slice,
    path: str = "action_future",
    current_cols: slice | None = None,
    log_eta: Tensor | None = None,
) -> Tensor:
    """Float attention mask (B, 1, L, L): 0 where ``allowed``, -inf where not, plus ``log_beta`` (B, F) on
    [action_rows, future_cols] (eq:hpim_logit_modulation), on [:, future_cols] with ``path = "all_future"``,
    and ``log_eta`` (B,) on [action_rows, current_cols] with ``path = "action_visual"``: the small
    backbone's ``hpim.modulation_bias``."""
    return modulation_bias(allowed, log_beta, action_rows, future_cols, current_cols, path, log_eta)


class BiasedMoTLayer(MoTLayer):
    """LeRobot's ``MoTLayer`` whose joint mixed attention can take a float mask.

    ``forward(mode="joint", float_mask=M, attention_mask=A, ...)`` runs LeRobot's
    ``_forward_joint`` unchanged (``A``, the boolean (L, L) mask, still passes its length check)
    but the one SDPA call over [video; action] uses ``M`` (B, 1, L, L) instead of ``A``.
    Without ``float_mask`` the layer is exactly LeRobot's.
    """

    _float_mask: Tensor | None = None

    @classmethod
    def from_layer(cls, layer: MoTLayer) -> BiasedMoTLayer:
        """The same blocks (shared, not copied) under this class; state-dict keys are unchanged."""
        return cls(
            blocks=dict(layer.blocks.items()),
            experts=dict(layer._experts),
            num_heads=layer.num_heads,
            attn_head_dim=layer.attn_head_dim,
            fp32_attention=layer.fp32_attention,
            mot_checkpoint_mixed_attn=layer.mot_checkpoint_mixed_attn,
        )

    def forward(self, mode: str, float_mask: Tensor | None = None, **kwargs: Any):
        if mode == "current_prefill":
            return self._forward_current_prefill(**kwargs)
        if mode == "joint_cached":
            return self._forward_joint_cached(**kwargs)
        if float_mask is None:
            return super().forward(mode, **kwargs)
        if mode != "joint":
            raise ValueError(f"a float attention mask is only supported in mode 'joint', got {mode!r}")
        self._float_mask = float_mask
        try:
            return super().forward(mode, **kwargs)
        finally:
            self._float_mask = None

    def _mixed_attention(self, q_cat: Tensor, k_cat: Tensor, v_cat: Tensor, attention_mask: Tensor) -> Tensor:
        if self._float_mask is not None:
            # SDPA wants a float mask in the query dtype: fp32 when LeRobot upcasts q/k/v.
            attention_mask = self._float_mask.to(dtype=torch.float32 if self.fp32_attention else v_cat.dtype)
        return super()._mixed_attention(q_cat, k_cat, v_cat, attention_mask)

    # -- the KV-cached joint step (ProWAMMoT.prefill_current / forward_cached) -------------------

    def _forward_current_prefill(
        self, x: Tensor, freqs: Tensor, t_mod: Tensor, contexts: dict[str, Tensor], context_mask: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, dict[str, tuple[Tensor, Tensor]]]:
        """The current frame's rows alone (they see only themselves): (x_out, K, V, each expert's cross K/V)."""
        cross = {name: _cross_kv(self.blocks[name], contexts[name]) for name in self.expert_order}
        q, k, v, residual, gate_msa, shift_mlp, scale_mlp, gate_mlp, _ = self._build_expert_attention_io(
            "video", x, freqs, t_mod
        )
        ones = torch.ones(x.shape[1], x.shape[1], dtype=torch.bool, device=x.device)
        mixed = MoTLayer._mixed_attention(self, q, k, v, ones)
        out = _post_block(self.blocks["video"], residual, mixed, gate_msa, shift_mlp, scale_mlp, gate_mlp,
                          cross["video"], context_mask)  # fmt: skip
        return out, k, v, cross

    def _forward_joint_cached(
        self,
        h_future: Tensor,
        h_action: Tensor,
        freqs: dict[str, Tensor],
        t_mod: dict[str, Tensor],
        context_mask: dict[str, Tensor],
        k_current: Tensor,
        v_current: Tensor,
        cross: dict[str, tuple[Tensor, Tensor]],
        rows_mask: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """``_forward_joint`` for the future and action rows, the current frame's K/V and the cross K/V given;
        ``rows_mask`` (F + H_a, L) boolean or (B, 1, F + H_a, L) float."""
        io_f = self._build_expert_attention_io("video", h_future, freqs["video"], t_mod["video"])
        io_a = self._build_expert_attention_io("action", h_action, freqs["action"], t_mod["action"])
        q = torch.cat([io_f[0], io_a[0]], dim=1)  # (B, F + H_a, D)
        k = torch.cat([k_current, io_f[1], io_a[1]], dim=1)  # (B, L, D)
        v = torch.cat([v_current, io_f[2], io_a[2]], dim=1)
        if rows_mask.is_floating_point():  # as _mixed_attention with a float mask
            rows_mask = rows_mask.to(dtype=torch.float32 if self.fp32_attention else v.dtype)
        mixed = MoTLayer._mixed_attention(self, q, k, v, rows_mask)
        n_f = h_future.shape[1]
        out = []
        for name, io, part in (("video", io_f, mixed[:, :n_f]), ("action", io_a, mixed[:, n_f:])):
            out.append(_post_block(self.blocks[name], io[3], part, *io[4:8], cross[name], context_mask[name]))
        return out[0], out[1]


def _cross_kv(block: nn.Module, context: Tensor) -> tuple[Tensor, Tensor]:
    """The keys and values of ``block``'s text cross-attention over ``context`` (B, L_ctx, D): the part of
    LeRobot's ``apply_cross_attention`` that does not depend on the queries."""
    attn = block.cross_attn
    b, width = context.shape[0], attn.num_heads * attn.head_dim
    return attn.norm_k(attn.k(context)).view(b, -1, width), attn.v(context).view(b, -1, width)


def _post_block(
    block: nn.Module,
    residual: Tensor,
    mixed: Tensor,
    gate_msa: Tensor,
    shift_mlp: Tensor,
    scale_mlp: Tensor,
    gate_mlp: Tensor,
    cross_kv: tuple[Tensor, Tensor],
    context_mask: Tensor,
) -> Tensor:
    """LeRobot's ``MoTLayer._apply_expert_post_block`` (output projection, cross-attention, FFN) with the
    cross-attention's keys and values given; ``context_mask`` (B, S, L_ctx) for these rows."""
    x = residual + gate_msa * block.project_self_attention_output(mixed)
    attn = block.cross_attn
    h = _apply_block_norm(block, "norm3", x)
    q = attn.norm_q(attn.q(h)).view(h.shape[0], -1, attn.num_heads * attn.head_dim)
    k, v = cross_kv
    ctx = fastwam_masked_attention(q=q, k=k, v=v, num_heads=attn.num_heads, ctx_mask=context_mask.unsqueeze(1),
                                   fp32_attention=block.fp32_attention)  # fmt: skip
    x = x + attn.o(ctx.to(dtype=attn.o.weight.dtype))
    return x + gate_mlp * block.ffn(modulate(_apply_block_norm(block, "norm2", x), shift_mlp, scale_mlp))


def dense_video_freqs(freqs: dict[str, Tensor]) -> Tensor:
    """The video expert's 3-D RoPE (LeRobot's ``rope_apply``) as one complex factor per token (S, 1, d/2),
    the form ``apply_dense_rope`` takes, so that a slice of the tokens can be rotated alone."""
    grid = freqs["grid_sizes"]
    if not bool((grid == grid[0]).all()):
        raise ValueError(f"every sample must have the same latent grid, got {grid.tolist()}")
    f, h, w = grid[0].tolist()
    table = freqs["freqs"]  # (positions, d/2) complex
    c = table.shape[1]
    t_f, t_h, t_w = table.split([c - 2 * (c // 3), c // 3, c // 3], dim=1)
    per_token = torch.cat(
        [
            t_f[:f].view(f, 1, 1, -1).expand(f, h, w, -1),
            t_h[:h].view(1, h, 1, -1).expand(f, h, w, -1),
            t_w[:w].view(1, 1, w, -1).expand(f, h, w, -1),
        ],
        dim=-1,
    )  # (f, h, w, d/2)
    return per_token.reshape(f * h * w, 1, -1)


@dataclass
class CurrentFrameCache:
    """What stays the same across the Euler steps of one chunk, computed at its first step.

    The current latent frame is given (not sampled), its tokens sit at flow time 0 and see only
    themselves (first-frame-causal), so at every layer their keys and values, and their output, do
    not change from step to step; nor do each expert's cross-attention keys and values of the
    text (+ proprio + progress) context. ``keys[l]``, ``values[l]`` (B, n_current, D_video) with RoPE
    applied; ``cross[l][expert]`` (K, V) (B, L_ctx, D); ``h_current`` (B, n_current, D_video), the
    current rows after the last layer (what the video head reads)."""

    n_current: int
    keys: list[Tensor]
    values: list[Tensor]
    cross: list[dict[str, tuple[Tensor, Tensor]]]
    h_current: Tensor


class ProWAMMoT(MoT):
    """LeRobot's ``MoT`` with ``BiasedMoTLayer`` layers and a per-layer future bias.

    ``forward(..., future_bias=None)`` is LeRobot's ``MoT.forward``. With a callback (given
    explicitly or made active by ``using_future_bias``, which is how LeRobot's own
    ``FastWAM`` training and sampling code reaches it), layer l gets
    ``future_bias_mask(attention_mask, future_bias(l, h_video[:, future]), ...)``; a ``Modulation``
    also names the path and, for ``"action_visual"``, the current-frame bias.
    """

    def __init__(self, mixtures: dict[str, nn.Module], mot_checkpoint_mixed_attn: bool = True) -> None:
        super().__init__(mixtures, mot_checkpoint_mixed_attn=mot_checkpoint_mixed_attn)
        if self.expert_order != ["video", "action"]:
            raise ValueError(f"ProWAMMoT needs the experts in order ['video', 'action'], got {self.expert_order}")
        self.layers = nn.ModuleList(BiasedMoTLayer.from_layer(layer) for layer in self.layers)
        self._active_bias: FutureBias | Modulation | None = None

    @contextmanager
    def using_future_bias(self, future_bias: FutureBias | Modulation | None) -> Iterator[None]:
        """Make ``future_bias`` the callback of every ``forward`` inside the block."""
        previous, self._active_bias = self._active_bias, future_bias
        try:
            yield
        finally:
            self._active_bias = previous

    def forward(
        self,
        embeds_all: dict[str, Tensor],
        attention_mask: Tensor,
        freqs_all: dict[str, Any],
        context_all: dict[str, dict | None],
        t_mod_all: dict[str, Tensor],
        future_bias: FutureBias | Modulation | None = None,
    ) -> dict[str, Tensor]:
        future_bias = future_bias if future_bias is not None else self._active_bias
        if future_bias is None:
            return super().forward(embeds_all, attention_mask, freqs_all, context_all, t_mod_all)
        mod = future_bias if isinstance(future_bias, Modulation) else Modulation(future_bias)
        video, action = embeds_all["video"], embeds_all["action"]
        n_video, n = video.shape[1], video.shape[1] + action.shape[1]
        if attention_mask.shape != (n, n) or attention_mask.dtype != torch.bool:
            raise ValueError(f"attention_mask must be a boolean ({n}, {n}) mask, got {tuple(attention_mask.shape)}")
        grid = freqs_all["video"]["grid_sizes"][0].tolist()  # [f, h, w] latent patches
        n_current = int(grid[1] * grid[2])  # tokens of the current (first) latent frame
        action_rows, future_cols, current_cols = slice(n_video, n), slice(n_current, n_video), slice(0, n_current)
        tokens_all = dict(embeds_all)
        for layer_idx, layer in enumerate(self.layers):
            h_future = tokens_all["video"][:, future_cols]  # (B, F, D_video), this layer's input
            log_beta = mod.future(layer_idx, h_future)  # (B, F)
            if log_beta.shape != h_future.shape[:2]:
                raise ValueError(
                    f"future_bias({layer_idx}, h) must return {tuple(h_future.shape[:2])}, got {tuple(log_beta.shape)}"
                )
            log_eta = mod.current(layer_idx) if mod.current is not None else None  # (B,)
            float_mask = future_bias_mask(
                attention_mask, log_beta, action_rows, future_cols, mod.path, current_cols, log_eta
            )
            tokens_all = layer(
                mode="joint",
                float_mask=float_mask,
                tokens_all=tokens_all,
                attention_mask=attention_mask,
                freqs_all=freqs_all,
                context_all=context_all,
                t_mod_all=t_mod_all,
            )
        return tokens_all

    @staticmethod
    def _n_current(attention_mask: Tensor, video_freqs: dict[str, Tensor]) -> int:
        grid = video_freqs["grid_sizes"][0].tolist()  # [f, h, w] latent patches
        n_current = int(grid[1] * grid[2])
        if attention_mask[:n_current, n_current:].any():
            raise ValueError(
                "the KV cache needs the current frame's tokens to see only themselves (first-frame-causal)"
            )
        return n_current

    @torch.no_grad()
    def prefill_current(
        self, video_pre: dict[str, Any], action_pre: dict[str, Any], attention_mask: Tensor
    ) -> CurrentFrameCache:
        """Run the current frame's tokens through every layer once (from LeRobot's ``pre_dit`` states of
        one step) and keep what ``forward_cached`` reuses at every step of the chunk."""
        n = self._n_current(attention_mask, video_pre["freqs"])
        x = video_pre["tokens"][:, :n]  # (B, n, D_video)
        freqs = dense_video_freqs(video_pre["freqs"])[:n]
        contexts = {"video": video_pre["context"], "action": action_pre["context"]}
        keys, values, cross = [], [], []
        for layer in self.layers:
            x, k, v, kv = layer(mode="current_prefill", x=x, freqs=freqs, t_mod=video_pre["t_mod"][:, :n],
                                contexts=contexts, context_mask=video_pre["context_mask"][:, :n])  # fmt: skip
            keys.append(k)
            values.append(v)
            cross.append(kv)
        return CurrentFrameCache(n, keys, values, cross, x)

    @torch.no_grad()
    def forward_cached(
        self,
        video_pre: dict[str, Any],
        action_pre: dict[str, Any],
        attention_mask: Tensor,
        cache: CurrentFrameCache,
        future_bias: FutureBias | Modulation | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``forward`` with the current frame from ``cache``: only the future video and the action rows are
        computed. Returns the video tokens (B, S, D_video), current rows from the cache, and the action
        tokens (B, H_a, D_action), as ``forward``'s ``tokens_all`` would hold them."""
        future_bias = future_bias if future_bias is not None else self._active_bias
        mod = None
        if future_bias is not None:
            mod = future_bias if isinstance(future_bias, Modulation) else Modulation(future_bias)
        n = cache.n_current
        h_future, h_action = video_pre["tokens"][:, n:], action_pre["tokens"]  # (B, F, D_v), (B, H_a, D_a)
        n_video = video_pre["tokens"].shape[1]
        total = n_video + h_action.shape[1]
        if attention_mask.shape != (total, total) or attention_mask.dtype != torch.bool:
            raise ValueError(
                f"attention_mask must be a boolean ({total}, {total}) mask, got {tuple(attention_mask.shape)}"
            )
        freqs = {"video": dense_video_freqs(video_pre["freqs"])[n:], "action": action_pre["freqs"]}
        t_mod = {"video": video_pre["t_mod"][:, n:], "action": action_pre["t_mod"]}
        context_mask = {"video": video_pre["context_mask"][:, n:], "action": action_pre["context_mask"]}
        action_rows, future_cols, current_cols = slice(n_video, total), slice(n, n_video), slice(0, n)
        for layer_idx, layer in enumerate(self.layers):
            rows_mask = attention_mask[n:]  # (F + H_a, L)
            if mod is not None:
                log_beta = mod.future(layer_idx, h_future)  # (B, F)
                if log_beta.shape != h_future.shape[:2]:
                    raise ValueError(
                        f"future_bias({layer_idx}, h) must return {tuple(h_future.shape[:2])}, "
                        f"got {tuple(log_beta.shape)}"
                    )
                log_eta = mod.current(layer_idx) if mod.current is not None else None  # (B,)
                rows_mask = future_bias_mask(
                    attention_mask, log_beta, action_rows, future_cols, mod.path, current_cols, log_eta
                )[:, :, n:]  # (B, 1, F + H_a, L)
            h_future, h_action = layer(mode="joint_cached", h_future=h_future, h_action=h_action, freqs=freqs,
                                       t_mod=t_mod, context_mask=context_mask, k_current=cache.keys[layer_idx],
                                       v_current=cache.values[layer_idx], cross=cache.cross[layer_idx],
                                       rows_mask=rows_mask)  # fmt: skip
        return torch.cat([cache.h_current, h_future], dim=1), h_action


# ---------------------------------------------------------------------------------------------
# Tiny stand-in VAE
# ---------------------------------------------------------------------------------------------


class PooledPixelVAE(nn.Module):
    """Parameter-free stand-in for the Wan2.2 VAE with its interface and compression.

    LeRobot's ``WanVideoVAE38`` only wraps a pretrained diffusers ``AutoencoderKLWan`` (48
    channels fixed), so the tiny backbone uses pooled-pixel patch latents instead (a frozen
    encoder that needs no weights, never a frozen random network). Like Wan2.2: 16x spatial, 4x
    temporal with the first frame on its own, pixels in [-1, 1]::

        (B, 3, 1 + 4k, H, W) -> frame 0 | means of frames 4i+1..4i+4 -> avg-pool 8 -> pixel-unshuffle 2
        -> (B, 12, 1 + k, H/16, W/16)
    """

    upsampling_factor = 16
    temporal_downsample_factor = 4
    pool = 8
    unshuffle = 2
    z_dim = 3 * unshuffle * unshuffle

    def _frames(self, videos: list[Tensor] | Tensor) -> Tensor:
        x = torch.stack(list(videos)) if isinstance(videos, (list, tuple)) else videos
        if x.ndim != 5 or x.shape[1] != 3:
            raise ValueError(f"PooledPixelVAE.encode expects (B, 3, T, H, W), got {tuple(x.shape)}")
        return x

    def encode(self, videos: list[Tensor] | Tensor, device: Any = None, tiled: bool = False, **_: Any) -> Tensor:
        x = self._frames(videos).float()
        b, c, t, h, w = x.shape
        if (t - 1) % 4 or h % 16 or w % 16:
            raise ValueError(f"PooledPixelVAE needs T % 4 == 1 and H, W multiples of 16, got T={t}, H={h}, W={w}")
        rest = x[:, :, 1:].reshape(b, c, (t - 1) // 4, 4, h, w).mean(dim=3)  # (B, 3, k, H, W)
        x = torch.cat([x[:, :, :1], rest], dim=2)  # (B, 3, 1 + k, H, W)
        x = F.avg_pool3d(x, kernel_size=(1, self.pool, self.pool))  # (B, 3, 1 + k, H/8, W/8)
        x = x.transpose(1, 2).flatten(0, 1)  # (B (1 + k), 3, H/8, W/8)
        x = F.pixel_unshuffle(x, self.unshuffle)  # (B (1 + k), 12, H/16, W/16)
        return x.unflatten(0, (b, -1)).transpose(1, 2).contiguous()  # (B, 12, 1 + k, H/16, W/16)

    def decode(self, hidden_states: list[Tensor] | Tensor, device: Any = None, tiled: bool = False, **_: Any) -> Tensor:
        z = torch.stack(list(hidden_states)) if isinstance(hidden_states, (list, tuple)) else hidden_states
        b, _, t, _, _ = z.shape
        x = F.pixel_shuffle(z.float().transpose(1, 2).flatten(0, 1), self.unshuffle)  # (B T, 3, H/8, W/8)
        x = F.interpolate(x, scale_factor=self.pool, mode="nearest").unflatten(0, (b, t)).transpose(1, 2)
        x = torch.cat([x[:, :, :1], x[:, :, 1:].repeat_interleave(4, dim=2)], dim=2)  # (B, 3, 1 + 4(T-1), H, W)
        return x.clamp(-1.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


@dataclass
class FastWAMBackboneConfig:
    """Sizes, variant, flow matching and weight folders of the Fast-WAM backbone.

    The defaults are the tiny CPU model; ``paper()`` gives LeRobot's Fast-WAM sizes (Wan2.2-5B
    video DiT, d_a = 1024 action expert, 30 layers). Weight folders are all optional: a
    component without one is randomly initialised (MoT) or replaced (VAE: ``PooledPixelVAE``;
    text: precomputed context features passed by the caller).
    """

    # Task.
    action_dim: int = 7  # action channels per step
    action_horizon: int = 8  # H_a (paper 32); a multiple of num_video_frames - 1
    num_video_frames: int = 9  # pixel frames per chunk (paper: a 33-frame window every 4th frame = 9); T % 4 == 1
    image_size: tuple[int, int] = (64, 64)  # (H, W) in pixels, multiples of 16
    proprio_dim: int | None = None  # state channels appended as one context token (LeRobot's proprio_encoder)
    progress_dim: int | None = None  # D_p of SS-DTPE's progress tokens Z_t, appended to the context; None = no SS-DTPE
    # Architecture (both experts share layers, heads and head width: one attention over both).
    num_layers: int = 2  # N_blk (paper 30; HPIM's schedule wants >= 3, 2 keeps the CPU test fast)
    num_heads: int = 2  # paper 24
    attn_head_dim: int = 16  # paper 128; the video width is num_heads x attn_head_dim (Wan's rule)
    video_ffn_dim: int = 64  # paper 14336
    action_hidden_dim: int = 24  # d_a (paper 1024)
    action_ffn_dim: int = 48  # paper 4096
    text_dim: int = 16  # width of the context features (umT5-XXL: 4096)
    freq_dim: int = 32  # sinusoidal timestep features (paper 256)
    patch_size: tuple[int, int, int] = (1, 2, 2)  # Wan's latent patch (t, h, w)
    variant: str = "joint"  # "joint": actions attend to future latents; "action_only": they do not
    vae: str = "pooled"  # "pooled": PooledPixelVAE; "wan22": Wan2.2 VAE from wan22_path/vae (needs diffusers)
    # Flow matching (LeRobot's WanContinuousFlowMatchScheduler).
    video_train_shift: float = 5.0
    video_infer_shift: float = 5.0
    action_train_shift: float = 5.0
    action_infer_shift: float = 5.0
    num_train_timesteps: int = 1000
    loss_lambda_video: float = 1.0  # weight of L_vid
    loss_lambda_action: float = 1.0  # weight of L_act
    num_inference_steps: int = 10  # Euler steps per chunk
    # Numerics.
    dtype: str = "float32"  # "bfloat16" on a GPU
    device: str = "cpu"  # FastWAM keeps the device it is built on: build where it will run
    fp32_attention: bool = True  # LeRobot's default: attention in fp32 even in bf16
    mot_checkpoint_mixed_attn: bool = False  # recompute the mixed attention in backward
    use_gradient_checkpointing: bool = False  # recompute the expert blocks in backward
    # Local weights (no downloads).
    fastwam_base_path: str | None = None  # lerobot/fastwam_base snapshot: model.safetensors (both experts)
    wan22_path: str | None = None  # Wan-AI/Wan2.2-TI2V-5B-Diffusers snapshot: vae/, text_encoder/
    umt5_path: str | None = None  # google/umt5-xxl snapshot: the tokenizer
    load_text_encoder: bool = False  # load umT5-XXL (wan22_path/text_encoder + umt5_path) to encode prompts
    tokenizer_max_len: int = 128  # prompt tokens (LeRobot's default)

    def __post_init__(self) -> None:
        self.image_size = tuple(self.image_size)
        self.patch_size = tuple(self.patch_size)
        positive = (
            "action_dim",
            "action_horizon",
            "num_layers",
            "num_heads",
            "attn_head_dim",
            "video_ffn_dim",
            "action_hidden_dim",
            "action_ffn_dim",
            "text_dim",
            "freq_dim",
            "num_train_timesteps",
            "num_inference_steps",
            "tokenizer_max_len",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"fastwam.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("proprio_dim", "progress_dim"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"fastwam.{name} must be None or >= 1, got {getattr(self, name)}")
        if self.attn_head_dim % 2 or self.freq_dim % 2:
            raise ValueError(
                f"fastwam.attn_head_dim ({self.attn_head_dim}) and freq_dim ({self.freq_dim}) must be even (RoPE)"
            )
        if self.num_video_frames < 5 or (self.num_video_frames - 1) % 4:
            raise ValueError(f"fastwam.num_video_frames must be 1 + 4k with k >= 1, got {self.num_video_frames}")
        if self.action_horizon % (self.num_video_frames - 1):
            raise ValueError(
                f"fastwam.action_horizon ({self.action_horizon}) must be a multiple of "
                f"num_video_frames - 1 ({self.num_video_frames - 1})"
            )
        h, w = self.image_size
        cell = 16 * self.patch_size[1], 16 * self.patch_size[2]
        if h % cell[0] or w % cell[1]:
            raise ValueError(f"fastwam.image_size {self.image_size} must be a multiple of {cell} (VAE 16 x patch)")
        if self.patch_size[0] != 1:
            raise ValueError(f"fastwam.patch_size[0] must be 1 (one latent frame per token row), got {self.patch_size}")
        if self.variant not in VARIANTS:
            raise ValueError(f"fastwam.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.vae not in VAES:
            raise ValueError(f"fastwam.vae must be one of {VAES}, got {self.vae!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"fastwam.dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
        if self.vae == "wan22" and self.wan22_path is None:
            raise ValueError("fastwam.vae = 'wan22' needs fastwam.wan22_path (the Wan2.2-TI2V-5B-Diffusers folder)")
        if self.load_text_encoder and (self.wan22_path is None or self.umt5_path is None):
            raise ValueError(
                "fastwam.load_text_encoder needs wan22_path and umt5_path, "
                f"got {self.wan22_path!r} and {self.umt5_path!r}"
            )

    @classmethod
    def tiny(cls, **overrides: Any) -> FastWAMBackboneConfig:
        """A 2-layer random model with the pooled-pixel VAE (the defaults) that runs on a CPU in seconds."""
        return cls(**overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> FastWAMBackboneConfig:
        """LeRobot's Fast-WAM sizes (its default_video_dit_config / default_action_dit_config), H_a = 32,
        9 frames at 224 x 448, Wan2.2 VAE, bf16 (pass ``vae="pooled"`` to time random weights)."""
        video, action = default_video_dit_config(7), default_action_dit_config(7)
        sizes = dict(
            action_horizon=32,
            num_video_frames=9,
            image_size=(224, 448),
            num_layers=video["num_layers"],
            num_heads=video["num_heads"],
            attn_head_dim=video["attn_head_dim"],
            video_ffn_dim=video["ffn_dim"],
            action_hidden_dim=action["hidden_dim"],
            action_ffn_dim=action["ffn_dim"],
            text_dim=video["text_dim"],
            freq_dim=video["freq_dim"],
            patch_size=tuple(video["patch_size"]),
            vae="wan22",
            dtype="bfloat16",
        )
        return cls(**{**sizes, **overrides})

    @property
    def video_hidden_dim(self) -> int:
        return self.num_heads * self.attn_head_dim

    @property
    def latent_dim(self) -> int:
        return 48 if self.vae == "wan22" else PooledPixelVAE.z_dim

    def video_dit_config(self) -> dict[str, Any]:
        """Kwargs of LeRobot's ``WanVideoDiT``: its Fast-WAM defaults with our sizes."""
        return {
            **default_video_dit_config(self.action_dim),
            "patch_size": list(self.patch_size),
            "in_dim": self.latent_dim,
            "out_dim": self.latent_dim,
            "hidden_dim": self.video_hidden_dim,
            "ffn_dim": self.video_ffn_dim,
            "freq_dim": self.freq_dim,
            "text_dim": self.text_dim,
            "num_heads": self.num_heads,
            "attn_head_dim": self.attn_head_dim,
            "num_layers": self.num_layers,
            "fp32_attention": self.fp32_attention,
            "use_gradient_checkpointing": self.use_gradient_checkpointing,
        }

    def action_dit_config(self) -> dict[str, Any]:
        """Kwargs of LeRobot's ``ActionDiT``."""
        return {
            **default_action_dit_config(self.action_dim),
            "hidden_dim": self.action_hidden_dim,
            "ffn_dim": self.action_ffn_dim,
            "num_heads": self.num_heads,
            "attn_head_dim": self.attn_head_dim,
            "num_layers": self.num_layers,
            "text_dim": self.text_dim,
            "freq_dim": self.freq_dim,
            "fp32_attention": self.fp32_attention,
            "use_gradient_checkpointing": self.use_gradient_checkpointing,
        }

    def required_weights(self) -> list[tuple[str, Path, str]]:
        """(field, path, what it is) of every local file or folder this config reads."""
        need = []
        if self.fastwam_base_path is not None:
            need.append(
                (
                    "fastwam_base_path",
                    Path(self.fastwam_base_path) / "model.safetensors",
                    "LeRobot's lerobot/fastwam_base checkpoint",
                )
            )
        if self.vae == "wan22":
            need.append(
                (
                    "wan22_path",
                    Path(self.wan22_path) / "vae" / "config.json",
                    "the Wan2.2 VAE of Wan-AI/Wan2.2-TI2V-5B-Diffusers",
                )
            )
        if self.load_text_encoder:
            need.append(
                (
                    "wan22_path",
                    Path(self.wan22_path) / "text_encoder" / "config.json",
                    "the umT5-XXL encoder of Wan-AI/Wan2.2-TI2V-5B-Diffusers",
                )
            )
            need.append(("umt5_path", Path(self.umt5_path), "the google/umt5-xxl tokenizer folder"))
        return need

    def check_weights(self) -> None:
        """Raise ``WeightsNotFoundError`` naming every missing local weight path (one line)."""
        missing = [
            f"fastwam.{name} -> {path} ({what})" for name, path, what in self.required_weights() if not path.exists()
        ]
        if missing:
            raise WeightsNotFoundError("pretrained weights not found: " + "; ".join(missing))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists; nested configs become dicts)."""
        return to_table(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FastWAMBackboneConfig:
        """Inverse of ``to_dict``; unknown keys and wrong types are an error."""
        return from_table(cls, data)


# ---------------------------------------------------------------------------------------------
# The backbone
# ---------------------------------------------------------------------------------------------


class FastWAMBackbone(FastWAM):
    """LeRobot's ``FastWAM`` with the joint mask, progress tokens and HPIM's future bias.

    Built by ``build_fastwam_backbone(cfg)``. Everything LeRobot's ``FastWAM`` does still works
    (``build_inputs``, ``training_loss``, ``infer_joint``); ``losses`` and ``infer_chunk`` are the
    ProWAM code path. Training samples are LeRobot's: ``video`` (B, 3, T, H, W) in [0, 1],
    ``action`` (B, H_a, A), ``context`` (B, L, text_dim) + ``context_mask`` (B, L), optional
    ``proprio`` (B, T, D_s), ``action_is_pad`` (B, H_a), ``image_is_pad`` (B, T), plus ours:
    ``progress`` (B, P, D_p) when ``progress_dim`` is set.
    """

    mot: ProWAMMoT

    def __init__(self, *args: Any, variant: str = "joint", progress_dim: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        if not isinstance(self.mot, ProWAMMoT):
            raise TypeError(f"FastWAMBackbone needs a ProWAMMoT, got {type(self.mot).__name__}")
        self.variant = variant
        self.progress_dim = progress_dim
        self.progress_encoder = (
            nn.Linear(progress_dim, self.text_dim).to(device=self.device, dtype=self.torch_dtype)
            if progress_dim is not None
            else None
        )  # Z_t (B, P, D_p) -> P context tokens, as LeRobot's proprio_encoder makes one

    @torch.no_grad()
    def _build_mot_attention_mask(
        self, video_seq_len: int, action_seq_len: int, video_tokens_per_frame: int, device: torch.device
    ) -> Tensor:
        """LeRobot's mask (video first-frame-causal, action -> [first frame, actions], video never
        sees actions), with action -> future latents opened in the joint variant."""
        mask = super()._build_mot_attention_mask(video_seq_len, action_seq_len, video_tokens_per_frame, device)
        if self.variant == "joint":
            mask[video_seq_len:, :video_seq_len] = True
        return mask

    def _append_progress_to_context(
        self, context: Tensor, context_mask: Tensor, progress: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        if self.progress_encoder is None:
            if progress is not None:
                raise ValueError("progress tokens were given but the backbone has progress_dim=None")
            return context, context_mask
        if progress is None or progress.ndim != 3 or progress.shape[-1] != self.progress_dim:
            got = None if progress is None else tuple(progress.shape)
            raise ValueError(f"progress must be (B, P, {self.progress_dim}), got {got}")
        tokens = self.progress_encoder(progress.to(device=context.device, dtype=self.torch_dtype))  # (B, P, text_dim)
        pad = torch.ones(tokens.shape[:2], dtype=torch.bool, device=context_mask.device)  # (B, P)
        return torch.cat([context, tokens.to(context.dtype)], dim=1), torch.cat([context_mask, pad], dim=1)

    def build_inputs(self, sample: dict[str, Tensor], tiled: bool = False) -> dict[str, Any]:
        inputs = super().build_inputs(sample, tiled=tiled)
        inputs["context"], inputs["context_mask"] = self._append_progress_to_context(
            inputs["context"], inputs["context_mask"], sample.get("progress")
        )
        return inputs

    def losses(
        self, sample: dict[str, Tensor], future_bias: FutureBias | Modulation | None = None
    ) -> dict[str, Tensor]:
        """Flow-matching losses of one batch through LeRobot's machinery, with the bias applied:
        ``loss_act`` (L_act), ``loss_vid`` (L_vid, future latents only) and their weighted sum ``loss``."""
        inputs = self.build_inputs(sample)
        targets = self._sample_training_targets(inputs)
        with self.mot.using_future_bias(future_bias):
            pred_video, pred_action = self._run_training_mot(inputs=inputs, targets=targets)
        loss_vid = self._compute_training_video_loss(
            inputs, pred_video, targets["target_video"], targets["timestep_video"]
        )
        loss_act = self._compute_training_action_loss(
            inputs, pred_action, targets["target_action"], targets["timestep_action"]
        )
        loss = self.loss_lambda_action * loss_act + self.loss_lambda_video * loss_vid
        return {"loss": loss, "loss_act": loss_act, "loss_vid": loss_vid}

    def training_loss(
        self, sample: dict[str, Tensor], tiled: bool = False, future_bias: FutureBias | Modulation | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """LeRobot's ``(loss, {"loss_video", "loss_action"})`` contract over ``losses``."""
        if tiled:
            raise NotImplementedError("tiled VAE encoding is not supported by FastWAMBackbone")
        out = self.losses(sample, future_bias=future_bias)
        return out["loss"], {
            "loss_video": self.loss_lambda_video * float(out["loss_vid"].detach()),
            "loss_action": self.loss_lambda_action * float(out["loss_act"].detach()),
        }

    @torch.no_grad()
    def encode_frames(self, frames: Tensor) -> Tensor:
        """Latents of pixel frames in [0, 1]: (B, 3, T, H, W) -> (B, z, 1 + (T - 1) / 4, H/16, W/16)."""
        return self._encode_video_latents(frames.to(device=self.device, dtype=self.torch_dtype)).to(self.torch_dtype)

    @torch.no_grad()
    def infer_chunk(
        self,
        first_frame: Tensor,
        context: Tensor,
        context_mask: Tensor,
        action_horizon: int,
        num_video_frames: int,
        progress: Tensor | None = None,
        proprio: Tensor | None = None,
        future_bias: FutureBias | Modulation | None = None,
        num_inference_steps: int = 10,
        seed: int | None = None,
        sigma_shift: float | None = None,
        kv_cache: bool = True,
    ) -> dict[str, Tensor]:
        """One action chunk by joint Euler sampling of future latents and actions (LeRobot's
        schedulers and ``_predict_joint_noise``), the bias callback called at every layer of
        every step: ``first_frame`` (B, 3, H, W) in [0, 1], ``context`` (B, L, text_dim),
        ``context_mask`` (B, L) -> ``action`` (B, H_a, A) and ``video_latents`` (B, z, T', h, w).

        With ``kv_cache`` the current frame's rows and the cross-attention keys and values of the
        context are computed at the first step only (``CurrentFrameCache``); the chunk is the same."""
        if first_frame.ndim != 4 or first_frame.shape[1] != 3:
            raise ValueError(f"first_frame must be (B, 3, H, W), got {tuple(first_frame.shape)}")
        if num_video_frames < 5 or (num_video_frames - 1) % self.vae.temporal_downsample_factor:
            raise ValueError(f"num_video_frames must be 1 + 4k with k >= 1, got {num_video_frames}")
        b = first_frame.shape[0]
        device, dtype = self.device, self.torch_dtype
        current = self.encode_frames(first_frame.unsqueeze(2))  # (B, z, 1, h, w)
        latent_t = (num_video_frames - 1) // self.vae.temporal_downsample_factor + 1
        generator = None if seed is None else torch.Generator(device="cpu").manual_seed(seed)
        latents_video = torch.randn((b, current.shape[1], latent_t, *current.shape[3:]), generator=generator)
        latents_action = torch.randn((b, action_horizon, self.action_expert.action_dim), generator=generator)
        latents_video, latents_action = latents_video.to(device, dtype), latents_action.to(device, dtype)
        latents_video[:, :, :1] = current

        context, context_mask = self._normalize_context_tensors(context, context_mask)
        if proprio is not None:
            context, context_mask = self._append_proprio_to_context(context, context_mask, proprio.to(device, dtype))
        context, context_mask = self._append_progress_to_context(context, context_mask, progress)
        fuse = bool(getattr(self.video_expert, "fuse_vae_embedding_in_latents", False))

        steps_v, deltas_v = self.infer_video_scheduler.build_inference_schedule(
            num_inference_steps, device=device, dtype=dtype, shift_override=sigma_shift
        )
        steps_a, deltas_a = self.infer_action_scheduler.build_inference_schedule(
            num_inference_steps, device=device, dtype=dtype, shift_override=sigma_shift
        )
        cache: CurrentFrameCache | None = None
        with self.mot.using_future_bias(future_bias):
            for t_v, d_v, t_a, d_a in zip(steps_v, deltas_v, steps_a, deltas_a, strict=True):
                if kv_cache:
                    pred_video, pred_action, cache = self._predict_joint_noise_cached(
                        latents_video, latents_action, t_v.expand(b), t_a.expand(b), context, context_mask, fuse, cache
                    )
                else:
                    pred_video, pred_action = self._predict_joint_noise(
                        latents_video=latents_video,
                        latents_action=latents_action,
                        timestep_video=t_v.expand(b),
                        timestep_action=t_a.expand(b),
                        context=context,
                        context_mask=context_mask,
                        fuse_vae_embedding_in_latents=fuse,
                    )
                latents_video = self.infer_video_scheduler.step(pred_video, d_v, latents_video)
                latents_action = self.infer_action_scheduler.step(pred_action, d_a, latents_action)
                latents_video[:, :, :1] = current  # the current frame is given, not sampled
        return {"action": latents_action.float(), "video_latents": latents_video.float()}

    def _predict_joint_noise_cached(
        self,
        latents_video: Tensor,
        latents_action: Tensor,
        timestep_video: Tensor,
        timestep_action: Tensor,
        context: Tensor,
        context_mask: Tensor,
        fuse_vae_embedding_in_latents: bool,
        cache: CurrentFrameCache | None,
    ) -> tuple[Tensor, Tensor, CurrentFrameCache]:
        """LeRobot's ``_predict_joint_noise`` through ``ProWAMMoT.forward_cached``; fills ``cache`` if None."""
        video_pre = self.video_expert.pre_dit(x=latents_video, timestep=timestep_video, context=context,
                                              context_mask=context_mask,
                                              fuse_vae_embedding_in_latents=fuse_vae_embedding_in_latents)  # fmt: skip
        action_pre = self.action_expert.pre_dit(
            action_tokens=latents_action, timestep=timestep_action, context=context, context_mask=context_mask
        )
        attention_mask = self._build_mot_attention_mask(
            video_seq_len=video_pre["tokens"].shape[1],
            action_seq_len=action_pre["tokens"].shape[1],
            video_tokens_per_frame=int(video_pre["meta"]["tokens_per_frame"]),
            device=video_pre["tokens"].device,
        )
        if cache is None:
            cache = self.mot.prefill_current(video_pre, action_pre, attention_mask)
        h_video, h_action = self.mot.forward_cached(video_pre, action_pre, attention_mask, cache)
        return self.video_expert.post_dit(h_video, video_pre), self.action_expert.post_dit(h_action, action_pre), cache


# ---------------------------------------------------------------------------------------------
# Building and loading
# ---------------------------------------------------------------------------------------------


def _build_vae(cfg: FastWAMBackboneConfig, dtype: torch.dtype) -> nn.Module:
    if cfg.vae == "pooled":
        return PooledPixelVAE()
    from lerobot.policies.fastwam.wan.adapters import WanVideoVAE38
    from lerobot.utils.import_utils import require_package

    require_package("diffusers", extra="fastwam")
    from diffusers import AutoencoderKLWan

    vae = AutoencoderKLWan.from_pretrained(str(cfg.wan22_path), subfolder="vae", torch_dtype=dtype)
    return WanVideoVAE38(dtype=dtype, device=cfg.device, pretrained=vae)


def _build_text(cfg: FastWAMBackboneConfig, dtype: torch.dtype) -> tuple[nn.Module | None, Any]:
    if not cfg.load_text_encoder:
        return None, None
    from lerobot.policies.fastwam.wan.components import build_wan_tokenizer, load_pretrained_wan_text_encoder

    encoder = load_pretrained_wan_text_encoder(
        model_id=str(cfg.wan22_path), subfolder="text_encoder", torch_dtype=dtype, device=cfg.device
    )
    if encoder.dim != cfg.text_dim:
        raise ValueError(f"fastwam.text_dim ({cfg.text_dim}) must equal the umT5 encoder width ({encoder.dim})")
    return encoder, build_wan_tokenizer(model_id=str(cfg.umt5_path), tokenizer_max_len=cfg.tokenizer_max_len)


# Tensors whose shape follows the action / state dimension: LeRobot reinitialises them when
# fine-tuning fastwam_base on another embodiment, and so do we. Any other mismatch is an error.
_EMBODIMENT_KEYS = ("mot.mixtures.action.action_encoder.", "mot.mixtures.action.head.", "proprio_encoder.")


def load_fastwam_base(model: FastWAMBackbone, path: str | Path) -> list[str]:
    """Load LeRobot's ``lerobot/fastwam_base`` (or any FastWAM policy) ``model.safetensors`` into
    ``model``; returns the keys left at their initial values (missing, or embodiment-specific with
    another shape)."""
    from safetensors.torch import load_file

    file = Path(path) / "model.safetensors"
    if not file.exists():
        raise WeightsNotFoundError(f"pretrained weights not found: fastwam.fastwam_base_path -> {file}")
    own = model.state_dict()
    state = {k.removeprefix("model."): v for k, v in load_file(str(file), device="cpu").items()}
    reinit = []
    for key in [k for k in state if k in own and state[k].shape != own[k].shape]:
        if not key.startswith(_EMBODIMENT_KEYS):
            raise ValueError(
                f"{file}: {key} has shape {tuple(state[key].shape)}, the backbone {tuple(own[key].shape)}; "
                "use FastWAMBackboneConfig.paper() sizes with fastwam_base"
            )
        reinit.append(key)
        del state[key]
    result = model.load_state_dict(state, strict=False)
    if result.unexpected_keys:
        logger.info(
            "fastwam_base: %d keys not used by the backbone: %s",
            len(result.unexpected_keys),
            result.unexpected_keys[:8],
        )
    left = sorted(set(result.missing_keys) | set(reinit))
    if left:
        logger.info("fastwam_base: %d tensors keep their initial values: %s", len(left), left[:8])
    return left


def build_fastwam_backbone(cfg: FastWAMBackboneConfig) -> FastWAMBackbone:
    """LeRobot's video DiT, action expert and MoT with our layers, the VAE and (optionally) umT5,
    from the local folders of ``cfg`` (checked first: a missing one raises ``WeightsNotFoundError``)."""
    cfg.check_weights()
    dtype = DTYPES[cfg.dtype]
    video_expert = WanVideoDiT(**cfg.video_dit_config()).to(device=cfg.device, dtype=dtype)
    action_expert = ActionDiT(**cfg.action_dit_config()).to(device=cfg.device, dtype=dtype)
    mot = ProWAMMoT(
        {"video": video_expert, "action": action_expert}, mot_checkpoint_mixed_attn=cfg.mot_checkpoint_mixed_attn
    )
    text_encoder, tokenizer = _build_text(cfg, dtype)
    model = FastWAMBackbone(
        video_expert=video_expert,
        action_expert=action_expert,
        mot=mot,
        vae=_build_vae(cfg, dtype),
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        text_dim=cfg.text_dim,
        proprio_dim=cfg.proprio_dim,
        device=cfg.device,
        torch_dtype=dtype,
        video_train_shift=cfg.video_train_shift,
        video_infer_shift=cfg.video_infer_shift,
        video_num_train_timesteps=cfg.num_train_timesteps,
        action_train_shift=cfg.action_train_shift,
        action_infer_shift=cfg.action_infer_shift,
        action_num_train_timesteps=cfg.num_train_timesteps,
        loss_lambda_video=cfg.loss_lambda_video,
        loss_lambda_action=cfg.loss_lambda_action,
        variant=cfg.variant,
        progress_dim=cfg.progress_dim,
    )
    if cfg.fastwam_base_path is not None:
        load_fastwam_base(model, cfg.fastwam_base_path)
    return model


def tiny_fastwam_backbone(**overrides: Any) -> FastWAMBackbone:
    """A randomly initialised 2-layer backbone with the pooled-pixel VAE (CPU, seconds)."""
    return build_fastwam_backbone(FastWAMBackboneConfig.tiny(**overrides))


__all__ = [
    "BiasedMoTLayer",
    "FastWAMBackbone",
    "FastWAMBackboneConfig",
    "FutureBias",
    "Modulation",
    "PooledPixelVAE",
    "ProWAMMoT",
    "WeightsNotFoundError",
    "build_fastwam_backbone",
    "future_bias_mask",
    "load_fastwam_base",
    "tiny_fastwam_backbone",
]
