"""Mixture-of-Transformers: modality-specific experts around one shared attention (eq:mot_update).

Each layer holds, per expert ("video" for the context and future-latent tokens, "action" for
the action tokens), its own adaLN-modulated norms, QKV and output projections and FFN; the
queries, keys and values of all tokens are concatenated and go through ONE softmax
attention with an additive float mask (0 allowed, -inf masked, plus HPIM's log(beta + eps)
on the action-query -> future-key logits). The sequence layout is::

    [ context (text, state, progress, current frame) | future latents (F) | actions (H_a) ]
      <------------------ video expert --------------> <-- action expert -->

``joint_mask`` builds the joint variant's attention mask; ``future_to_action=False``
gives the action-only variant (action -> future closed).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class Layout:
    """Token counts of the three segments; slices into the concatenated sequence."""

    context: int  # C: text + state + progress + current-frame tokens
    current: int  # tokens of the current frame, the last ``current`` of the context
    future: int  # F = future latent frames x spatial tokens
    action: int  # H_a

    @property
    def total(self) -> int:
        return self.context + self.future + self.action

    @property
    def video(self) -> int:
        return self.context + self.future

    @property
    def context_cols(self) -> slice:
        return slice(0, self.context)

    @property
    def current_cols(self) -> slice:
        return slice(self.context - self.current, self.context)

    @property
    def future_cols(self) -> slice:
        return slice(self.context, self.context + self.future)

    @property
    def action_rows(self) -> slice:
        return slice(self.video, self.total)


def joint_mask(layout: Layout, action_sees_future: bool = True, device: torch.device | None = None) -> Tensor:
    """Boolean (L, L) mask, True = query row may attend to key column.

    context <-> context; future -> context and future (the current frame never sees the future:
    first-frame-causal); action -> context (current frame, text, state, progress), future
    (joint variant only) and actions; nothing but actions sees actions.
    """
    n = layout.total
    m = torch.zeros(n, n, dtype=torch.bool, device=device)
    c, v = layout.context, layout.video
    m[:c, :c] = True
    m[c:v, :v] = True
    m[v:, :c] = True
    m[v:, v:] = True
    if action_sees_future:
        m[v:, c:v] = True
    return m


def timestep_embedding(sigma: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of the flow time sigma in [0, 1] (scaled by 1000, as Wan does): (...,) -> (..., dim)."""
    half = dim // 2
    dtype = sigma.dtype if sigma.is_floating_point() else torch.float32
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=sigma.device, dtype=dtype) / half)
    args = sigma.to(dtype)[..., None] * 1000.0 * freqs  # (..., half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def expand_segments(x: Tensor, segments: tuple[int, ...]) -> Tensor:
    """Per-segment rows (B, K, D) -> per-token rows (B, sum(segments), D): row k repeated segments[k] times."""
    if len(segments) == 1:
        return x  # broadcasts over the tokens
    return torch.cat([x[:, k : k + 1].expand(-1, n, -1) for k, n in enumerate(segments)], dim=1)


class Expert(nn.Module):
    """One expert's weights for one layer: adaLN(sigma) -> QKV | output -> adaLN -> FFN.

    The adaLN modulation depends on the token's flow time only, which is one value per segment of
    tokens (clean context, noisy futures, noisy actions): it is computed once per segment and row,
    (B, K, 6 D), and broadcast over the segment's tokens.
    """

    def __init__(self, dim: int, ffn_mult: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_mult * dim), nn.GELU(), nn.Linear(ffn_mult * dim, dim))
        self.modulation = nn.Linear(dim, 6 * dim)  # shift/scale/gate for attention and FFN, from emb(sigma)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def modulations(self, t_emb: Tensor, segments: tuple[int, ...]) -> tuple[Tensor, ...]:
        """Shift, scale and gate of attention and FFN, 6 x (B, N, D) (or (B, 1, D) for one segment), from the
        flow-time embedding ``t_emb`` (B, K, D) of each of the K token segments (lengths ``segments``)."""
        return tuple(expand_segments(m, segments) for m in self.modulation(t_emb).chunk(6, dim=-1))

    def pre(
        self, x: Tensor, t_emb: Tensor | None, segments: tuple[int, ...], mod: tuple[Tensor, ...] | None = None
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """QKV (B, N, 3D) of the modulated input, and the modulation kept for ``post``: ``modulations(t_emb,
        segments)``, or ``mod`` when the caller computed it already (a sampler, once per flow time)."""
        if mod is None:
            assert t_emb is not None
            mod = self.modulations(t_emb, segments)
        h = self.norm1(x) * (1 + mod[1]) + mod[0]
        return self.qkv(h), mod

    def post(self, x: Tensor, attn: Tensor, mod: tuple[Tensor, ...]) -> Tensor:
        x = x + mod[2] * self.out(attn)
        h = self.norm2(x) * (1 + mod[4]) + mod[3]
        return x + mod[5] * self.ffn(h)


def shared_attention(q: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> tuple[Tensor, Tensor]:
    """softmax(q k^T / sqrt(d_h) + bias) v over ALL keys; q, k, v (B, H, L, d_h), bias (B, 1, L, L).

    Returns the output (B, H, L, d_h) and the attention weights (B, H, L, L).
    """
    logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]) + bias  # (B, H, L, L)
    weights = logits.softmax(dim=-1)
    return weights @ v, weights


BiasFn = Callable[[int, Tensor], Tensor]  # (layer, future hidden (B, F, D)) -> bias (B, 1, L, L)


class MoTLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ffn_mult: int) -> None:
        super().__init__()
        self.heads = heads
        self.video = Expert(dim, ffn_mult)
        self.action = Expert(dim, ffn_mult)

    def forward(
        self,
        h_video: Tensor,
        h_action: Tensor,
        emb_video: Tensor,
        emb_action: Tensor,
        bias: Tensor,
        return_weights: bool = False,
        video_segments: tuple[int, ...] | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """``emb_video`` (B, K, D) per video segment (``video_segments``; default one per token),
        ``emb_action`` (B, 1, D) for all action tokens or (B, Na, D) per token."""
        b, nv, d = h_video.shape
        video_segments = video_segments or (1,) * nv
        action_segments = (h_action.shape[1],) if emb_action.shape[1] == 1 else (1,) * h_action.shape[1]
        qkv_v, mod_v = self.video.pre(h_video, emb_video, video_segments)  # (B, Nv, 3D)
        qkv_a, mod_a = self.action.pre(h_action, emb_action, action_segments)  # (B, Na, 3D)
        qkv = torch.cat([qkv_v, qkv_a], dim=1)  # (B, L, 3D)
        q, k, v = qkv.reshape(b, qkv.shape[1], 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (B, H, L, dh)
        if return_weights:
            out, weights = shared_attention(q, k, v, bias)
        else:
            out, weights = F.scaled_dot_product_attention(q, k, v, attn_mask=bias), None
        out = out.transpose(1, 2).reshape(b, -1, d)  # (B, L, D)
        return self.video.post(h_video, out[:, :nv], mod_v), self.action.post(h_action, out[:, nv:], mod_a), weights

    def _heads(self, qkv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, n, three_d = qkv.shape
        q, k, v = qkv.reshape(b, n, 3, self.heads, three_d // 3 // self.heads).permute(2, 0, 3, 1, 4)
        return q, k, v  # each (B, H, N, dh)

    def context_step(self, h_context: Tensor, emb_context: Tensor, bias: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The context rows alone (they attend to the context only): next hidden (B, C, D) and their keys and
        values (B, H, C, dh), which every later query of this layer reuses."""
        b, c, d = h_context.shape
        qkv, mod = self.video.pre(h_context, emb_context, (c,))
        q, k, v = self._heads(qkv)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias).transpose(1, 2).reshape(b, c, d)
        return self.video.post(h_context, out, mod), k, v

    def cached_step(
        self,
        h_future: Tensor,
        h_action: Tensor,
        k_context: Tensor,
        v_context: Tensor,
        bias: Tensor,
        mods: StepModulations,
    ) -> tuple[Tensor, Tensor]:
        """The future and action rows against [cached context | future | action] keys; ``bias`` (B, 1, F + Na, L);
        ``mods``: this layer's modulations of the future and action rows at this flow time
        (``MoT.step_modulations``)."""
        b, nf, d = h_future.shape
        qkv_f, mod_f = self.video.pre(h_future, None, (nf,), mods[0])
        qkv_a, mod_a = self.action.pre(h_action, None, (h_action.shape[1],), mods[1])
        q, k, v = self._heads(torch.cat([qkv_f, qkv_a], dim=1))  # (B, H, F + Na, dh)
        k, v = torch.cat([k_context, k], dim=2), torch.cat([v_context, v], dim=2)  # (B, H, L, dh)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias).transpose(1, 2).reshape(b, -1, d)
        return self.video.post(h_future, out[:, :nf], mod_f), self.action.post(h_action, out[:, nf:], mod_a)


StepModulations = tuple[tuple[Tensor, ...], tuple[Tensor, ...]]  # one layer's (future, action) adaLN terms


@dataclass
class ContextCache:
    """Every layer's keys and values of the context rows, (B, H, C, dh) each, and the mask of the rows
    that are still sampled.

    The context is clean (flow time 0) and attends to itself alone, so its keys and values are the
    same at every Euler step of a chunk: computed once (``MoT.cache_context``), reused by
    ``MoT.forward_cached`` for the future and action rows. ``row_bias`` (B or 1, 1, F + H_a, L) is the
    attention mask of those rows as an additive bias (0 / -inf), the base of every layer's bias;
    ``progress_kv`` what the modulation of the bias needs of the chunk's progress at every layer (HPIM's
    ``progress_kv``: the keys and values of Z_t in each relevance branch).
    """

    keys: list[Tensor]
    values: list[Tensor]
    row_bias: Tensor | None = None
    progress_kv: list[Any] | None = None


class MoT(nn.Module):
    """A stack of MoT layers; ``bias_fn(l, h_future)`` supplies each layer's additive attention bias."""

    def __init__(self, dim: int, heads: int, ffn_mult: int, layers: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"MoT width {dim} must be divisible by heads {heads}")
        self.dim = dim
        self.layers = nn.ModuleList(MoTLayer(dim, heads, ffn_mult) for _ in range(layers))
        self.t_mlp_video = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.t_mlp_action = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(
        self,
        h_video: Tensor,
        h_action: Tensor,
        sigma_video: Tensor,
        sigma_action: Tensor,
        layout: Layout,
        bias_fn: BiasFn,
        return_weights: bool = False,
    ) -> tuple[Tensor, Tensor, list[Tensor]]:
        """h_video (B, C + F, D), h_action (B, H_a, D); sigma_video (B, 2): the flow time of the context
        (0) and of the future latents, sigma_action (B,) of the actions -> final hidden states and
        (optionally) every layer's attention weights."""
        emb_v = self.t_mlp_video(timestep_embedding(sigma_video, self.dim))  # (B, 2, D): context, futures
        emb_a = self.t_mlp_action(timestep_embedding(sigma_action[:, None], self.dim))  # (B, 1, D)
        segments = (layout.context, layout.future)
        all_weights = []
        for i, layer in enumerate(self.layers):
            bias = bias_fn(i, h_video[:, layout.future_cols])  # (B, 1, L, L)
            h_video, h_action, w = layer(h_video, h_action, emb_v, emb_a, bias, return_weights, segments)
            if w is not None:
                all_weights.append(w)
        return h_video, h_action, all_weights

    def cache_context(self, h_context: Tensor, bias: Tensor) -> ContextCache:
        """``h_context`` (B, C, D) through every layer; ``bias`` (B, 1, C, C) is the context rows' block."""
        sigma = h_context.new_zeros(h_context.shape[0], 1)  # (B, 1): clean context
        emb = self.t_mlp_video(timestep_embedding(sigma, self.dim))  # (B, 1, D)
        keys, values = [], []
        for layer in self.layers:
            h_context, k, v = layer.context_step(h_context, emb, bias)
            keys.append(k)
            values.append(v)
        return ContextCache(keys, values)

    def step_modulations(self, sigma_future: Tensor, sigma_action: Tensor) -> list[list[StepModulations]]:
        """The adaLN modulations of the future and action rows at S flow times (S,) each, per step and layer
        (each term (S=1, 1, D), broadcast over the batch): they depend on the flow time alone, so a sampler
        computes the whole grid's in one pass per layer instead of one per Euler step."""
        emb_f = self.t_mlp_video(timestep_embedding(sigma_future[:, None], self.dim))  # (S, 1, D)
        emb_a = self.t_mlp_action(timestep_embedding(sigma_action[:, None], self.dim))  # (S, 1, D)
        per_layer = [
            (layer.video.modulations(emb_f, (1,)), layer.action.modulations(emb_a, (1,))) for layer in self.layers
        ]
        steps = range(sigma_future.shape[0])
        return [
            [(tuple(m[i : i + 1] for m in mf), tuple(m[i : i + 1] for m in ma)) for mf, ma in per_layer] for i in steps
        ]

    def forward_cached(
        self,
        h_future: Tensor,
        h_action: Tensor,
        bias_fn: BiasFn,
        cache: ContextCache,
        mods: list[StepModulations],
    ) -> tuple[Tensor, Tensor]:
        """As ``forward`` for the future (B, F, D) and action (B, H_a, D) rows, the context from ``cache``;
        equal to ``forward``'s future and action outputs (the context never attends to them).

        ``bias_fn(l, h_future)`` returns the bias of these rows only, (B, 1, F + H_a, L); ``mods`` holds each
        layer's modulations at this step's flow time (one entry of ``step_modulations``: one flow time for the
        whole batch, as a sampler has)."""
        for i, layer in enumerate(self.layers):
            bias = bias_fn(i, h_future)  # (B, 1, F + H_a, L)
            h_future, h_action = layer.cached_step(h_future, h_action, cache.keys[i], cache.values[i], bias, mods[i])
        return h_future, h_action
