"""SS-DTPE: the Self-Supervised Dual-Temporal Progress Encoder, all of it in this file.

Paper Sec. "Self-Supervised Dual-Temporal Progress Encoder" (eq:short_term_tokens ..
eq:progress_evidence_attention); the training objectives live in ``losses.py``. The
selective state-space step follows Mamba (Gu & Dao, 2023, "Mamba: Linear-Time Sequence
Modeling with Selective State Spaces"), run one step at a time over the control ticks.

Reading order: config -> recurrent state -> short-term encoder (phi_obs, phi_act, FiLM,
bidirectional cross-attention, psi) -> long-term aggregators (Mamba and the ablation
alternatives) -> Progress Attention -> the model with its prefix and temporal heads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prowam_data.tomlconfig import from_table, to_table

AGGREGATORS = ("mamba", "lstm", "transformer", "none")
INPUTS = ("full", "time_only")


@dataclass
class SSDTPEConfig:
    """Every SS-DTPE hyper-parameter; defaults are the paper's sizes, ``cpu_preset()`` a small model.

    Optional widths left at ``None`` follow ``hidden`` (read them resolved through
    ``prefix_width`` / ``lstm_width``), so ``dataclasses.replace(cfg, hidden=...)`` keeps them tied.
    """

    # Architecture (shared).
    hidden: int = 256  # D, width of every token
    heads: int = 8  # attention heads of every Attn(.)
    ffn_mult: int = 4  # FFN inner width = ffn_mult * D (eq:progress_evidence_attention)
    progress_tokens: int = 8  # P, number of progress tokens Z_t^prog

    # Short-term action-observation encoder (eq:short_term_tokens .. eq:short_term_evidence).
    obs_channels: int = 256  # phi_obs conv channels (paper: 256)
    obs_downsample: int = 16  # phi_obs patch size = stride (paper: spatial downsample 16)
    image_size: tuple[int, int] = (128, 128)  # (H, W) of O_t; both divisible by obs_downsample
    text_dim: int = 384  # width of the text encoder's token features c_i (set by the caller)

    # Long-term progress aggregator (eq:progress_selective_params, eq:progress_memory_update).
    aggregator: str = "mamba"  # one of AGGREGATORS; "lstm" / "transformer" / "none" are the paper's ablation
    mamba_state: int = 16  # N, SSM state size per channel
    mamba_conv: int = 4  # width of the causal depthwise conv over time (state keeps the last width-1 inputs)
    mamba_expand: int = 2  # expand, the SSM runs on expand * D channels
    mamba_dt_min: float = 0.001  # Delta init range (Mamba paper: softplus(bias) ~ log-uniform [1e-3, 1e-1])
    mamba_dt_max: float = 0.1
    lstm_hidden: int | None = None  # "lstm" ablation: LSTMCell width (None -> D)
    transformer_context: int = 16  # K, "transformer" ablation attends causally over its last K inputs R
    # eq:progress_evidence_attention: Z_t = FFN(LN(U_t)) as printed (False), or U_t + FFN(LN(U_t)) (True).
    # With the residual, and P~_t = Z_{t-1} + ... of eq:progress_memory_update, Z_t is a running sum that grows
    # with t (std ~1500 after 100 frames on the sample): a built-in clock whose size drowns the evidence
    # (README "What stage 1 learns"). Run configs saved before this switch existed load with True.
    ffn_residual: bool = False

    # Progress-source control ("time-only" variant of the ablations).
    inputs: str = "full"  # one of INPUTS; "time_only" replaces E_t by an embedding of t / mean_episode_length
    mean_episode_length: float = 100.0  # training set's mean episode length in frames (set by the caller)

    # Heads.
    prefix_dim: int | None = None  # output width of W_c and of g(.) (None -> D)
    temp_dim: int = 128  # output width of g_temp(.)

    # Objectives (eq:ss_dtpe_loss).
    tau_p: float = 0.1  # tau_p, prefix-alignment temperature
    tau_c: float = 0.1  # tau_c, InfoNCE temperature
    lambda_ord: float = 0.2  # lambda_ord
    lambda_temp: float = 1.0  # lambda_temp
    # objective ablation switches; with all three off nothing trains the encoder: stage 1 then writes
    # its random initialisation (seeded), the paper's "no objective" row
    use_sem: bool = True
    use_ord: bool = True
    use_temp: bool = True
    delta_neg: int = 8  # Delta_neg: same-episode frames with |k - t| > delta_neg are negatives
    delta_r: float = 0.2  # Delta_r: other episodes' frames with |r_k - r_t| > delta_r are negatives

    def __post_init__(self) -> None:
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        for name in (
            "hidden",
            "heads",
            "ffn_mult",
            "progress_tokens",
            "obs_channels",
            "obs_downsample",
            "text_dim",
            "mamba_state",
            "mamba_conv",
            "mamba_expand",
            "lstm_hidden",
            "transformer_context",
            "prefix_dim",
            "temp_dim",
            "delta_neg",
        ):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.hidden % self.heads != 0:
            raise ValueError(f"hidden (D={self.hidden}) must be divisible by heads ({self.heads})")
        for axis, size in zip(("H", "W"), self.image_size, strict=True):
            if size % self.obs_downsample != 0:
                raise ValueError(
                    f"image_size {axis}={size} must be divisible by obs_downsample ({self.obs_downsample})"
                )
        if self.aggregator not in AGGREGATORS:
            raise ValueError(f"aggregator must be one of {AGGREGATORS}, got {self.aggregator!r}")
        if self.inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {INPUTS}, got {self.inputs!r}")
        if not 0.0 < self.mamba_dt_min <= self.mamba_dt_max:
            raise ValueError(f"need 0 < mamba_dt_min ({self.mamba_dt_min}) <= mamba_dt_max ({self.mamba_dt_max})")
        for name in ("tau_p", "tau_c", "mean_episode_length"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("lambda_ord", "lambda_temp", "delta_r"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def trains(self) -> bool:
        """Some objective is on (else the encoder keeps its initialisation)."""
        return self.use_sem or self.use_ord or self.use_temp

    @classmethod
    def cpu_preset(cls, **overrides: Any) -> SSDTPEConfig:
        """A small model that trains on a 2-core CPU (64x64 images, D = 64); keyword arguments override."""
        preset: dict[str, Any] = dict(
            hidden=64,
            heads=4,
            ffn_mult=2,
            progress_tokens=8,
            mamba_state=16,
            obs_channels=64,
            obs_downsample=16,
            image_size=(64, 64),
            temp_dim=64,
        )
        preset.update(overrides)
        return cls(**preset)

    @property
    def prefix_width(self) -> int:
        """Output width of W_c and g(.): ``prefix_dim``, or D when it is None."""
        return self.hidden if self.prefix_dim is None else self.prefix_dim

    @property
    def lstm_width(self) -> int:
        """LSTMCell width of the "lstm" ablation: ``lstm_hidden``, or D when it is None."""
        return self.hidden if self.lstm_hidden is None else self.lstm_hidden

    @property
    def num_obs_tokens(self) -> int:
        """S = (H / ds) * (W / ds), the number of observation tokens X_t."""
        return (self.image_size[0] // self.obs_downsample) * (self.image_size[1] // self.obs_downsample)

    def normalise_time(self, t: Tensor) -> Tensor:
        """The "time_only" input: frame index t divided by the training set's mean episode length."""
        return t.float() / self.mean_episode_length

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists; nested configs become dicts)."""
        return to_table(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SSDTPEConfig:
        """Inverse of ``to_dict``; unknown keys and wrong types are an error."""
        return from_table(cls, data, defaults={"ffn_residual": True})  # saved before the switch: the residual


# ----------------------------------------------------------------------------------------
# Recurrent state


@dataclass
class ProgressState:
    """Everything SS-DTPE carries from step t - 1 to step t, for a batch of B rows.

    ``z`` is Z_{t-1}^prog. ``z_init`` is a reference to the learned Z_{-1} (the parameter,
    never detached, so that reset rows train it). The other fields belong to one
    aggregator and are None for the others.
    """

    z: Tensor  # (B, P, D) Z_{t-1}
    z_init: Tensor  # (P, D) learned Z_{-1}
    h: Tensor | None = None  # mamba: SSM state (B, P, E, N), E = expand * D; lstm: hidden (B, P, H)
    conv: Tensor | None = None  # mamba: last mamba_conv - 1 conv inputs x, oldest first (B, P, E, K - 1)
    c: Tensor | None = None  # lstm: cell (B, P, H)
    buf: Tensor | None = None  # transformer: past R, index 0 = newest (B, K, P, D)
    buf_len: Tensor | None = None  # transformer: how many entries of buf are filled (B,) long

    def _tensors(self) -> dict[str, Tensor]:
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name != "z_init" and getattr(self, f.name) is not None
        }

    def detach(self) -> ProgressState:
        """Cut the graph between windows (truncated backprop through time); values are unchanged."""
        return replace(self, **{k: v.detach() for k, v in self._tensors().items()})

    def reset(self, mask: Tensor) -> ProgressState:
        """A new state whose rows with ``mask`` (B,) True are the initial state (Z_{-1}, zeros elsewhere)."""
        batch = self.z.shape[0]
        if mask.shape != (batch,):
            raise ValueError(f"reset mask must have shape ({batch},), got {tuple(mask.shape)}")
        mask = mask.to(device=self.z.device, dtype=torch.bool)
        new: dict[str, Tensor] = {}
        for name, value in self._tensors().items():
            m = mask.view(batch, *([1] * (value.dim() - 1)))  # (B, 1, ...)
            init = self.z_init.expand_as(value) if name == "z" else torch.zeros_like(value)
            new[name] = torch.where(m, init, value)
        return replace(self, **new)


# ----------------------------------------------------------------------------------------
# Short-term action-observation encoder (eq:short_term_tokens .. eq:short_term_evidence)


class MLP(nn.Module):
    """Token-wise FFN: Linear -> GELU -> Linear."""

    def __init__(self, dim: int, mult: int) -> None:
        super().__init__()
        self.fc = nn.Linear(dim, mult * dim)
        self.proj = nn.Linear(mult * dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(F.gelu(self.fc(x)))


class ObservationTokenizer(nn.Module):
    """phi_obs: O_t (B, 3, H, W) in [0, 1] -> X_t (B, S, D).

    Patch conv (kernel = stride = obs_downsample) to obs_channels, GELU, Linear to D, plus a
    learned 2-D position embedding (one vector per patch). The GELU between the conv and
    the Linear is ours (the paper does not print phi_obs); without it the two would
    collapse into one linear patch embedding.
    """

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, cfg.obs_channels, kernel_size=cfg.obs_downsample, stride=cfg.obs_downsample)
        self.proj = nn.Linear(cfg.obs_channels, cfg.hidden)
        self.pos = nn.Parameter(torch.randn(cfg.num_obs_tokens, cfg.hidden) * 0.02)

    def forward(self, image: Tensor) -> Tensor:
        x = self.conv(image * 2.0 - 1.0)  # (B, C, H/ds, W/ds), pixels mapped to [-1, 1]
        x = x.flatten(2).transpose(1, 2)  # (B, S, C)
        return self.proj(F.gelu(x)) + self.pos  # (B, S, D)


class ActionTokenizer(nn.Module):
    """phi_act: a_{t-1} (B, A) -> U_{t-1} (B, A, D), one token per action dimension.

    Token k = a_k * w_k + e_k ("count from the action dimension"); at t = 0 of an episode
    (``is_first``) a learned start-action token set replaces them.
    """

    def __init__(self, cfg: SSDTPEConfig, action_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(action_dim, cfg.hidden) * 0.02)  # w_k
        self.embed = nn.Parameter(torch.randn(action_dim, cfg.hidden) * 0.02)  # e_k
        self.start = nn.Parameter(torch.randn(action_dim, cfg.hidden) * 0.02)  # start-action tokens

    def forward(self, prev_action: Tensor, is_first: Tensor) -> Tensor:
        u = prev_action.unsqueeze(-1) * self.weight + self.embed  # (B, A, D)
        return torch.where(is_first.view(-1, 1, 1), self.start.expand_as(u), u)  # (B, A, D)


class TextFiLM(nn.Module):
    """Instruction FiLM: mean of the token features over the mask -> (gamma_L, beta_L), each (B, D).

    The output layer starts at zero, so FiLM starts as the identity.
    """

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        self.fc = nn.Linear(cfg.text_dim, cfg.hidden)
        self.out = nn.Linear(cfg.hidden, 2 * cfg.hidden)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, text_tokens: Tensor, text_mask: Tensor) -> tuple[Tensor, Tensor]:
        m = text_mask.unsqueeze(-1).to(text_tokens.dtype)  # (B, M, 1)
        pooled = (text_tokens * m).sum(1) / m.sum(1).clamp(min=1.0)  # (B, Dt)
        gamma, beta = self.out(F.silu(self.fc(pooled))).chunk(2, dim=-1)  # (B, D) each
        return gamma, beta


class Projection(nn.Module):
    """A lightweight projection module (psi_o, psi_a, psi_e): LayerNorm -> Linear."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ln = nn.LayerNorm(dim)
        self.fc = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.ln(x))


class ShortTermEncoder(nn.Module):
    """(O_t, a_{t-1}, L) -> evidence E_t (B, S + A, D)  (eq:short_term_tokens .. eq:short_term_evidence)."""

    def __init__(self, cfg: SSDTPEConfig, action_dim: int) -> None:
        super().__init__()
        self.obs = ObservationTokenizer(cfg)
        self.act = ActionTokenizer(cfg, action_dim)
        self.film = TextFiLM(cfg)
        self.attn_oa = nn.MultiheadAttention(cfg.hidden, cfg.heads, batch_first=True)  # o <- a
        self.attn_ao = nn.MultiheadAttention(cfg.hidden, cfg.heads, batch_first=True)  # a <- o
        self.psi_o = Projection(cfg.hidden)
        self.psi_a = Projection(cfg.hidden)
        self.psi_e = Projection(cfg.hidden)

    def forward(
        self, image: Tensor, prev_action: Tensor, is_first: Tensor, text_tokens: Tensor, text_mask: Tensor
    ) -> Tensor:
        x = self.obs(image)  # (B, S, D) X_t
        u = self.act(prev_action, is_first)  # (B, A, D) U_{t-1}
        gamma, beta = self.film(text_tokens, text_mask)  # (B, D) each
        x = x * (1.0 + gamma.unsqueeze(1)) + beta.unsqueeze(1)  # (B, S, D) X~_t
        f_oa = x + self.attn_oa(x, u, u, need_weights=False)[0]  # (B, S, D) F^{o<-a}
        f_ao = u + self.attn_ao(u, x, x, need_weights=False)[0]  # (B, A, D) F^{a<-o}
        return self.psi_e(torch.cat([self.psi_o(f_oa), self.psi_a(f_ao)], dim=1))  # (B, S + A, D) E_t


class TimeEvidence(nn.Module):
    """The "time_only" control: E_t = one token embedding t_norm = t / mean_episode_length, (B, 1, D)."""

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        self.fc = nn.Linear(1, cfg.hidden)
        self.proj = nn.Linear(cfg.hidden, cfg.hidden)

    def forward(self, t_norm: Tensor) -> Tensor:
        return self.proj(F.gelu(self.fc(t_norm.view(-1, 1, 1))))  # (B, 1, D)


# ----------------------------------------------------------------------------------------
# Long-term progress aggregators: Z_{t-1} -> P~_t (eq:progress_selective_params, eq:progress_memory_update)
#
# Each aggregator has ``init_fields(batch, device, dtype)`` (its part of the initial
# ProgressState) and ``forward(state) -> (P~_t (B, P, D), state with its fields updated)``.
# Weights are shared across the P progress tokens (they act as a batch of P sequences).


class MambaAggregator(nn.Module):
    """One selective state-space step per control tick (Mamba parameterisation).

    R = LN(Z_{t-1}); [x, g] = in_proj(R); x = SiLU(causal depthwise conv over time of x);
    Delta = softplus(Linear(x)); B_t, C_t = Linear(x); A = -exp(A_log);
    h_t = exp(Delta A) h_{t-1} + (Delta B_t) x; y = C_t h_t + D_skip x; y = y * SiLU(g);
    P~_t = Z_{t-1} + out_proj(y).
    """

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        d, e, n = cfg.hidden, cfg.mamba_expand * cfg.hidden, cfg.mamba_state
        self.expand_dim, self.state_dim, self.conv_width = e, n, cfg.mamba_conv
        self.ln = nn.LayerNorm(d)
        self.in_proj = nn.Linear(d, 2 * e)
        self.conv = nn.Conv1d(e, e, kernel_size=cfg.mamba_conv, groups=e)  # only its weight/bias are used
        self.dt_proj = nn.Linear(e, e)
        self.b_proj = nn.Linear(e, n, bias=False)
        self.c_proj = nn.Linear(e, n, bias=False)
        self.A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(e, 1))  # (E, N)
        self.D_skip = nn.Parameter(torch.ones(e))
        self.out_proj = nn.Linear(e, d)
        # Mamba's Delta init: softplus(bias) log-uniform in [dt_min, dt_max].
        dt = torch.exp(
            torch.rand(e) * (math.log(cfg.mamba_dt_max) - math.log(cfg.mamba_dt_min)) + math.log(cfg.mamba_dt_min)
        ).clamp(min=1e-4)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus

    def init_fields(self, batch: int, p: int, device: torch.device, dtype: torch.dtype) -> dict[str, Tensor]:
        return {
            "h": torch.zeros(batch, p, self.expand_dim, self.state_dim, device=device, dtype=dtype),
            "conv": torch.zeros(batch, p, self.expand_dim, self.conv_width - 1, device=device, dtype=dtype),
        }

    def forward(self, state: ProgressState) -> tuple[Tensor, ProgressState]:
        assert state.h is not None and state.conv is not None
        r = self.ln(state.z)  # (B, P, D) R_{t-1}
        x, g = self.in_proj(r).chunk(2, dim=-1)  # (B, P, E) each
        window = torch.cat([state.conv, x.unsqueeze(-1)], dim=-1)  # (B, P, E, K) oldest first
        x = F.silu((window * self.conv.weight.squeeze(1)).sum(-1) + self.conv.bias)  # (B, P, E)
        dt = F.softplus(self.dt_proj(x))  # (B, P, E) Delta_t
        b = self.b_proj(x)  # (B, P, N) B_t
        c = self.c_proj(x)  # (B, P, N) C_t
        a = -torch.exp(self.A_log)  # (E, N)
        a_bar = torch.exp(dt.unsqueeze(-1) * a)  # (B, P, E, N)
        b_bar = dt.unsqueeze(-1) * b.unsqueeze(-2)  # (B, P, E, N)
        h = a_bar * state.h + b_bar * x.unsqueeze(-1)  # (B, P, E, N) h_t
        y = (h * c.unsqueeze(-2)).sum(-1) + self.D_skip * x  # (B, P, E)
        y = y * F.silu(g)  # (B, P, E)
        p_tilde = state.z + self.out_proj(y)  # (B, P, D)
        return p_tilde, replace(state, h=h, conv=window[..., 1:])


class LSTMAggregator(nn.Module):
    """Ablation: an LSTMCell over R_{t-1} (each token a row, weights shared), P~_t = Z_{t-1} + Linear(h)."""

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        self.hidden_dim = cfg.lstm_width
        self.ln = nn.LayerNorm(cfg.hidden)
        self.cell = nn.LSTMCell(cfg.hidden, cfg.lstm_width)
        self.out = nn.Linear(cfg.lstm_width, cfg.hidden)

    def init_fields(self, batch: int, p: int, device: torch.device, dtype: torch.dtype) -> dict[str, Tensor]:
        zeros = torch.zeros(batch, p, self.hidden_dim, device=device, dtype=dtype)
        return {"h": zeros, "c": zeros.clone()}

    def forward(self, state: ProgressState) -> tuple[Tensor, ProgressState]:
        assert state.h is not None and state.c is not None
        b, p, d = state.z.shape
        r = self.ln(state.z).reshape(b * p, d)  # (B*P, D) R_{t-1}
        hx = (state.h.reshape(b * p, self.hidden_dim), state.c.reshape(b * p, self.hidden_dim))  # (B*P, H) each
        h, c = self.cell(r, hx)  # (B*P, H) each
        h, c = h.view(b, p, self.hidden_dim), c.view(b, p, self.hidden_dim)  # (B, P, H) each
        return state.z + self.out(h), replace(state, h=h, c=c)


class TransformerAggregator(nn.Module):
    """Ablation: R_{t-1}'s tokens attend causally over the last K steps' R (itself included).

    The buffer holds the K most recent R (newest first, so it is causal by construction);
    a learned lag embedding (ours) tells the attention how old each entry is, and unfilled
    entries are masked out. P~_t = Z_{t-1} + Attn(Q = R_{t-1}, K = V = buffer).
    """

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        self.context = cfg.transformer_context
        self.ln = nn.LayerNorm(cfg.hidden)
        self.lag = nn.Parameter(torch.randn(cfg.transformer_context, cfg.hidden) * 0.02)  # (K, D)
        self.attn = nn.MultiheadAttention(cfg.hidden, cfg.heads, batch_first=True)

    def init_fields(self, batch: int, p: int, device: torch.device, dtype: torch.dtype) -> dict[str, Tensor]:
        return {
            "buf": torch.zeros(batch, self.context, p, self.lag.shape[1], device=device, dtype=dtype),
            "buf_len": torch.zeros(batch, device=device, dtype=torch.long),
        }

    def forward(self, state: ProgressState) -> tuple[Tensor, ProgressState]:
        assert state.buf is not None and state.buf_len is not None
        b, p, _ = state.z.shape
        r = self.ln(state.z)  # (B, P, D) R_{t-1}
        buf = torch.cat([r.unsqueeze(1), state.buf[:, :-1]], dim=1)  # (B, K, P, D)
        buf_len = (state.buf_len + 1).clamp(max=self.context)  # (B,)
        kv = (buf + self.lag[None, :, None]).flatten(1, 2)  # (B, K*P, D)
        empty = torch.arange(self.context, device=r.device)[None] >= buf_len[:, None]  # (B, K)
        empty = empty.unsqueeze(-1).expand(b, self.context, p).flatten(1)  # (B, K*P)
        q = r + self.lag[0]  # (B, P, D)
        out = self.attn(q, kv, kv, key_padding_mask=empty, need_weights=False)[0]  # (B, P, D)
        return state.z + out, replace(state, buf=buf, buf_len=buf_len)


class NoAggregator(nn.Module):
    """Ablation: no recurrence; P~_t = Z_{-1} every step, so Z_t depends only on E_t."""

    def init_fields(self, batch: int, p: int, device: torch.device, dtype: torch.dtype) -> dict[str, Tensor]:
        return {}

    def forward(self, state: ProgressState) -> tuple[Tensor, ProgressState]:
        return state.z_init.expand_as(state.z), state  # (B, P, D)


def make_aggregator(cfg: SSDTPEConfig) -> nn.Module:
    if cfg.aggregator == "mamba":
        return MambaAggregator(cfg)
    if cfg.aggregator == "lstm":
        return LSTMAggregator(cfg)
    if cfg.aggregator == "transformer":
        return TransformerAggregator(cfg)
    return NoAggregator()


# ----------------------------------------------------------------------------------------
# Progress Attention (eq:progress_evidence_attention)


class ProgressAttention(nn.Module):
    """Z_t = FFN(P~_t + Attn(Q = P~_t, K = E_t, V = E_t)), shared by all aggregators.

    Norms the paper does not print: the query goes through a LayerNorm (pre-norm; the
    residual stays on the raw P~_t as printed) and the FFN is pre-norm, Z = FFN(LN(U)),
    U = P~_t + Attn(...). E_t is already normalised by psi_e. ``ffn_residual = True`` adds
    a residual around the FFN, Z = U + FFN(LN(U)) (the default before; it makes Z_t a
    running sum over time).
    """

    def __init__(self, cfg: SSDTPEConfig) -> None:
        super().__init__()
        self.ln_q = nn.LayerNorm(cfg.hidden)
        self.attn = nn.MultiheadAttention(cfg.hidden, cfg.heads, batch_first=True)
        self.ln_ffn = nn.LayerNorm(cfg.hidden)
        self.ffn = MLP(cfg.hidden, cfg.ffn_mult)
        self.residual = cfg.ffn_residual

    def forward(self, p_tilde: Tensor, evidence: Tensor) -> Tensor:
        u = p_tilde + self.attn(self.ln_q(p_tilde), evidence, evidence, need_weights=False)[0]  # (B, P, D)
        z = self.ffn(self.ln_ffn(u))  # (B, P, D)
        return u + z if self.residual else z  # Z_t


# ----------------------------------------------------------------------------------------
# The model


class SSDTPE(nn.Module):
    """Self-Supervised Dual-Temporal Progress Encoder.

    ::

        O_t (B,3,H,W)   a_{t-1} (B,A)  is_first     text c_1..c_M (B,M,Dt)
            |               |             |              |
          phi_obs         phi_act <-------+ (start     mean over mask
            |               |               tokens)      |
         X_t (B,S,D)     U_{t-1} (B,A,D)           FiLM -> gamma_L, beta_L
            |               |                            |
            +--> X~_t = X_t * (1 + gamma_L) + beta_L <---+
                    |       |
            bidirectional cross-attention (o<-a, a<-o), residual
                    |       |
            psi_e([psi_o(F^{o<-a}); psi_a(F^{a<-o})])  = E_t (B, S+A, D)
                                |                         ("time_only": E_t = emb(t_norm), (B,1,D))
        Z_{t-1} (B,P,D) --+     |
          |               |     |
        LN -> R_{t-1}     |     |
          |               |     |
        Mamba step  (h_{t-1}, conv state -> h_t)   [or LSTM / causal Transformer / none]
          |               |     |
          +-- Linear -> (+) = P~_t
                          |     |
          Progress Attention: U = P~_t + Attn(Q=P~_t, K=V=E_t); Z_t = FFN(LN(U))
                          |        (ffn_residual = True: Z_t = U + FFN(LN(U)))
                          |
                       Z_t (B,P,D) --> next step
                          |
              +-----------+------------+
              |                        |
          g(mean_P Z) vs p_j       g_temp(mean_P Z)
          (prefix logits, M)       (u_t, unit norm)

    ``step`` runs one control tick; ``forward`` loops ``step`` over a window. The state is
    explicit (``ProgressState``): carry it across windows (``detach()`` it for truncated
    backprop); rows whose ``is_first`` is True are reset before the step.
    """

    def __init__(self, cfg: SSDTPEConfig, action_dim: int) -> None:
        super().__init__()
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self.cfg = cfg
        self.action_dim = action_dim
        self.short_term = ShortTermEncoder(cfg, action_dim) if cfg.inputs == "full" else None
        self.time_evidence = TimeEvidence(cfg) if cfg.inputs == "time_only" else None
        self.z_init = nn.Parameter(torch.randn(cfg.progress_tokens, cfg.hidden) * 0.02)  # (P, D) Z_{-1}
        self.aggregator = make_aggregator(cfg)
        self.progress_attn = ProgressAttention(cfg)
        # Heads: "lightweight projection heads" g and g_temp (LayerNorm -> Linear on the token mean), W_c.
        self.w_c = nn.Linear(cfg.text_dim, cfg.prefix_width, bias=False)
        self.g = nn.Sequential(nn.LayerNorm(cfg.hidden), nn.Linear(cfg.hidden, cfg.prefix_width))
        self.g_temp = nn.Sequential(nn.LayerNorm(cfg.hidden), nn.Linear(cfg.hidden, cfg.temp_dim))

    # -- state ----------------------------------------------------------------------------

    def initial_state(self, batch: int, device: torch.device | str | None = None) -> ProgressState:
        """Z_{-1} for every row, plus the aggregator's zero state."""
        device = self.z_init.device if device is None else torch.device(device)
        z_init = self.z_init.to(device)
        z = z_init.unsqueeze(0).expand(batch, -1, -1)  # (B, P, D)
        extra = self.aggregator.init_fields(batch, self.cfg.progress_tokens, device, z_init.dtype)
        return ProgressState(z=z, z_init=z_init, **extra)

    # -- forward --------------------------------------------------------------------------

    def evidence(
        self,
        image: Tensor,
        prev_action: Tensor,
        is_first: Tensor,
        text_tokens: Tensor,
        text_mask: Tensor,
        t_norm: Tensor,
    ) -> Tensor:
        """E_t (B, S + A, D), or (B, 1, D) for inputs="time_only"."""
        if self.time_evidence is not None:
            return self.time_evidence(t_norm)
        assert self.short_term is not None
        h, w = self.cfg.image_size
        if image.shape[1:] != (3, h, w):
            raise ValueError(f"image must be (B, 3, {h}, {w}) as in cfg.image_size, got {tuple(image.shape)}")
        if prev_action.shape[-1] != self.action_dim:
            raise ValueError(f"prev_action must have {self.action_dim} dims, got {tuple(prev_action.shape)}")
        return self.short_term(image, prev_action, is_first, text_tokens, text_mask)

    def step(
        self,
        image: Tensor,
        prev_action: Tensor,
        is_first: Tensor,
        text_tokens: Tensor,
        text_mask: Tensor,
        t_norm: Tensor,
        state: ProgressState,
    ) -> tuple[Tensor, ProgressState]:
        """One control tick: (O_t, a_{t-1}, L, Z_{t-1}) -> (Z_t (B, P, D), new state).

        image (B, 3, H, W) float in [0, 1]; prev_action (B, A); is_first (B,) bool (t = 0 of an
        episode: the row's state is reset and the start-action tokens are used); text_tokens
        (B, M, Dt) with text_mask (B, M) bool (True = real token); t_norm (B,) float, only read
        by inputs="time_only" (use ``cfg.normalise_time``).
        """
        state = replace(state, z_init=self.z_init).reset(is_first)  # rebind Z_{-1}: a loaded state trains it too
        evidence = self.evidence(image, prev_action, is_first, text_tokens, text_mask, t_norm)  # (B, S+A, D)
        p_tilde, state = self.aggregator(state)  # (B, P, D) P~_t
        z = self.progress_attn(p_tilde, evidence)  # (B, P, D) Z_t
        return z, replace(state, z=z)

    def forward(
        self,
        images: Tensor,
        prev_actions: Tensor,
        is_first: Tensor,
        text_tokens: Tensor,
        text_mask: Tensor,
        t_norm: Tensor,
        state: ProgressState,
    ) -> tuple[Tensor, ProgressState]:
        """``step`` over a window: images (B, W, 3, H, W), prev_actions (B, W, A), is_first and t_norm
        (B, W) -> (Z (B, W, P, D), final state)."""
        zs = []
        for i in range(images.shape[1]):
            z, state = self.step(
                images[:, i], prev_actions[:, i], is_first[:, i], text_tokens, text_mask, t_norm[:, i], state
            )
            zs.append(z)
        return torch.stack(zs, dim=1), state  # (B, W, P, D)

    # -- heads ----------------------------------------------------------------------------

    def prefix_logits(self, z: Tensor, text_tokens: Tensor, prefix_mask: Tensor) -> Tensor:
        """cos(g(Z), p_j) / tau_p for j = 1..M; z (..., P, D) with ... = (B,) or (B, W) -> (..., M).

        p_j = mean of W_c c_i over the unmasked i <= j (the cumulative mean of the
        instruction's token features); positions with prefix_mask False are -inf.
        """
        lead = z.shape[:-2]
        b, m, _ = text_tokens.shape
        q = F.normalize(self.g(z.mean(-2)), dim=-1)  # (..., Dp)
        q = q.reshape(b, -1, q.shape[-1])  # (B, W or 1, Dp)
        mask = prefix_mask.to(torch.bool)
        wc = self.w_c(text_tokens) * mask.unsqueeze(-1)  # (B, M, Dp)
        count = mask.cumsum(1).clamp(min=1).unsqueeze(-1).to(wc.dtype)  # (B, M, 1)
        p = F.normalize(wc.cumsum(1) / count, dim=-1)  # (B, M, Dp) p_j
        logits = torch.bmm(q, p.transpose(1, 2)) / self.cfg.tau_p  # (B, W or 1, M)
        logits = logits.masked_fill(~mask.unsqueeze(1), float("-inf"))  # (B, W or 1, M)
        return logits.reshape(*lead, m)  # (..., M)

    @staticmethod
    def expected_position(logits: Tensor) -> Tensor:
        """s_hat = sum_j j pi_j, j = 1..M, pi = softmax(logits): (..., M) -> (...)."""
        j = torch.arange(1, logits.shape[-1] + 1, device=logits.device, dtype=logits.dtype)  # (M,)
        return (logits.softmax(-1) * j).sum(-1)  # (...)

    def temporal_embedding(self, z: Tensor) -> Tensor:
        """u = Norm(g_temp(mean over P of Z)): (..., P, D) -> (..., temp_dim)."""
        return F.normalize(self.g_temp(z.mean(-2)), dim=-1)  # (..., temp_dim)
