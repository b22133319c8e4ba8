"""HPIM: Hierarchical Progress-Conditioned Imagination Modulation (paper Sec. 4.3).

eq:hpim_global_context .. eq:hpim_attention_weight, one function or module per equation:

- ``GlobalGate``: G_t = [phi_o(O_t); phi_L(L); Z_t; Delta Z_t], h^g = Attn(q^g, G_t, G_t),
  d_t = sigmoid(MLP_g(h^g))  (eq:hpim_global_context, eq:hpim_global_gate);
- ``LocalRelevance`` (one per MoT layer): U = Attn(Q=H_v, K=V=Z_t), H_bar = H_v + U,
  R = H_bar + SelfAttn(H_bar), rho = MLP_omega(R), omega = F * softmax_f(rho)
  (eq:hpim_progress_conditioned_future .. eq:hpim_local_weights);
- ``layer_schedule``: eta_l = delta + (psi - delta) sin(pi l / (N_blk - 1))^nu (eq:hpim_layer_schedule);
- ``HPIM.log_beta``: log(beta + eps), beta = eta_l [(1 - d_t) + d_t omega] (eq:hpim_final_coefficient,
  eq:hpim_logit_modulation); ``modulation_bias`` turns it into an additive bias on the
  action-query -> future-key logits only, inside the one softmax over all keys (eq:hpim_attention_weight).

d_t is computed once per frame and shared by every layer, head, action query and Euler step;
omega is per layer (and per Euler step, since H_v changes). H_bar is a side branch: it is not
fed back into the video stream. Every ablation of the paper's HPIM tables is a switch of
``HPIMConfig``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prowam_data.tomlconfig import from_table, to_table

GATES = ("learned", "one", "zero")  # "one" = the d_t = 1 ablation; "zero" = d_t = 0 (uniform layer scaling)
RELEVANCES = ("learned", "uniform")  # "uniform" = omega = 1 ablation
SCHEDULES = ("middle", "uniform")  # "uniform" = eta_l equal to the mean of the middle-emphasised schedule
PATHS = ("action_future", "action_visual", "all_future")  # where log(beta + eps) is added
RELEVANCE_WIDTHS = ("hpim", "video")  # the relevance branch at hpim.dim (projected H_v) or at H_v's own width


@dataclass
class HPIMConfig:
    """Every HPIM hyper-parameter and ablation switch (paper defaults)."""

    dim: int = 64  # width of HPIM's own tokens (phi_o, phi_L, Z projections, relevance branch)
    heads: int = 4  # heads of the gate attention and the relevance attentions
    psi: float = 1.0  # psi, maximum modulation strength (eq:hpim_layer_schedule)
    delta: float = 0.1  # delta, minimum modulation strength
    nu: float = 1.0  # nu, sharpness of the middle-layer emphasis
    eps: float = 1e-4  # epsilon of log(beta + eps) (eq:hpim_logit_modulation)
    lambda_gate: float = 0.05  # lambda_gate, weight of L_gate (eq:hpim_training_objective)
    # Ablation switches (each one row of the paper's ablations).
    gate: str = "learned"  # one of GATES
    relevance: str = "learned"  # one of RELEVANCES
    schedule: str = "middle"  # one of SCHEDULES
    use_delta_z: bool = True  # False drops Delta Z_t from G_t ("no Delta Z")
    gate_progress: bool = True  # False drops Z_t and Delta Z_t from G_t ("gate without progress")
    relevance_progress: bool = True  # False drops the progress cross-attention U ("local relevance without progress")
    path: str = "action_future"  # one of PATHS ("modulation path" ablation)
    gate_supervision: bool = True  # False drops L_gate ("no gate supervision")
    # Implementation forms (not ablations of the paper). True: h^g = q^g + Attn(q^g, G_t), a residual on the
    # query (not in the paper); False: the paper's h^g = Attn(Q = q^g, K = V = G_t) (eq. hpim_global_gate)
    gate_residual: bool = True
    # width of the relevance branch: "hpim" projects H_v to hpim.dim first (not in the paper); "video" is the
    # paper's H_bar = H_v + Attn(H_v, Z, Z) at the video expert's width (eq. hpim_progress_conditioned_future)
    relevance_width: str = "hpim"

    def __post_init__(self) -> None:
        for name in ("dim", "heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"hpim.{name} must be >= 1, got {getattr(self, name)}")
        if self.dim % self.heads:
            raise ValueError(f"hpim.dim ({self.dim}) must be divisible by hpim.heads ({self.heads})")
        if not 0.0 < self.delta <= self.psi:
            raise ValueError(f"need 0 < hpim.delta ({self.delta}) <= hpim.psi ({self.psi})")
        if self.nu <= 0 or self.eps <= 0:
            raise ValueError(f"hpim.nu ({self.nu}) and hpim.eps ({self.eps}) must be > 0")
        if self.lambda_gate < 0:
            raise ValueError(f"hpim.lambda_gate must be >= 0, got {self.lambda_gate}")
        for name, allowed in (
            ("gate", GATES), ("relevance", RELEVANCES), ("schedule", SCHEDULES), ("path", PATHS),
            ("relevance_width", RELEVANCE_WIDTHS),
        ):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise ValueError(f"hpim.{name} must be one of {allowed}, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (tuples become lists; nested configs become dicts)."""
        return to_table(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HPIMConfig:
        """Inverse of ``to_dict``; unknown keys and wrong types are an error."""
        return from_table(cls, data)


def layer_schedule(num_layers: int, psi: float, delta: float, nu: float, uniform: bool = False) -> Tensor:
    """eta_l = delta + (psi - delta) sin(pi l / (N_blk - 1))^nu, l = 0..N_blk-1 -> (N_blk,).

    ``uniform`` gives every layer the mean of that schedule (the "uniform schedule" ablation).
    With N_blk = 1 the single layer gets psi; with N_blk = 2 both get delta (sin 0 = sin pi = 0).
    """
    if num_layers < 1:
        raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    if num_layers == 1:
        eta = torch.tensor([psi], dtype=torch.float64)
    else:
        l = torch.arange(num_layers, dtype=torch.float64)  # noqa: E741 (the paper's l)
        s = torch.sin(math.pi * l / (num_layers - 1)).clamp(min=0.0)  # sin(pi) is 1e-16, not 0
        eta = delta + (psi - delta) * s**nu
    if uniform:
        eta = torch.full_like(eta, float(eta.mean()))
    return eta.float()


class _Attn(nn.Module):
    """Multi-head attention with pre-LayerNorm on the queries and keys.

    The weights are ``nn.MultiheadAttention``'s (state-dict keys unchanged); the forward pass is its
    math written out (one projection per role, one SDPA call, no dropout), which skips the module's
    per-call argument checks: these attentions are small, and run at every layer of every Euler step.
    ``kv`` may be given as ``project_kv``'s keys and values, computed once for several queries."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)

    def project_kv(self, kv: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values (B, H, N, d_h) of the key/value tokens ``kv`` (B, N, D)."""
        d, h = self.attn.embed_dim, self.attn.num_heads
        w, bias = self.attn.in_proj_weight, self.attn.in_proj_bias
        kv_n = self.norm_kv(kv)
        b, n, _ = kv_n.shape
        k = F.linear(kv_n, w[d : 2 * d], bias[d : 2 * d]).view(b, n, h, d // h).transpose(1, 2)  # (B, H, N, dh)
        v = F.linear(kv_n, w[2 * d :], bias[2 * d :]).view(b, n, h, d // h).transpose(1, 2)  # (B, H, N, dh)
        return k, v

    def forward(self, q: Tensor, kv: Tensor | tuple[Tensor, Tensor], key_padding_mask: Tensor | None = None) -> Tensor:
        """q (B, Nq, D) attends to ``kv`` (B, N, D) or its ``project_kv``; ``key_padding_mask`` (B, N), True =
        ignore (a row keeps at least one key)."""
        d, h = self.attn.embed_dim, self.attn.num_heads
        k, v = self.project_kv(kv) if isinstance(kv, Tensor) else kv
        b, nq, _ = q.shape
        qp = F.linear(self.norm_q(q), self.attn.in_proj_weight[:d], self.attn.in_proj_bias[:d])
        qh = qp.view(b, nq, h, d // h).transpose(1, 2)  # (B, H, Nq, dh)
        mask = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]  # True = attend
        out = F.scaled_dot_product_attention(qh, k, v, attn_mask=mask).transpose(1, 2).reshape(b, nq, d)
        return self.attn.out_proj(out)


class GlobalGate(nn.Module):
    """d_t = sigmoid(MLP_g(h^g)), h^g = Attn(Q=q^g, K=V=G_t) (+ q^g with ``gate_residual``),
    G_t = [phi_o(O_t); phi_L(L); Z_t; Delta Z_t]."""

    def __init__(self, cfg: HPIMConfig, obs_dim: int, text_dim: int, progress_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.phi_o = nn.Linear(obs_dim, d)  # lightweight projection of the current-frame tokens
        self.phi_l = nn.Linear(text_dim, d)  # lightweight projection of the instruction tokens
        self.phi_z = nn.Linear(progress_dim, d) if cfg.gate_progress else None
        self.phi_dz = nn.Linear(progress_dim, d) if cfg.gate_progress and cfg.use_delta_z else None
        self.type_emb = nn.Parameter(torch.zeros(4, d))  # which part of G_t a token comes from
        self.q_g = nn.Parameter(torch.randn(1, 1, d) * 0.02)  # q^g
        self.attn = _Attn(d, cfg.heads)
        self.mlp_g = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))

    def context(self, obs_tokens: Tensor, text_tokens: Tensor, text_mask: Tensor, z: Tensor, z_prev: Tensor):
        """G_t (B, S + M + 2P, d) and its key padding mask (True = ignore)."""
        parts = [self.phi_o(obs_tokens) + self.type_emb[0], self.phi_l(text_tokens) + self.type_emb[1]]
        pad = [torch.zeros(obs_tokens.shape[:2], dtype=torch.bool, device=obs_tokens.device), ~text_mask.bool()]
        if self.phi_z is not None:
            parts.append(self.phi_z(z) + self.type_emb[2])
            pad.append(torch.zeros(z.shape[:2], dtype=torch.bool, device=z.device))
        if self.phi_dz is not None:
            parts.append(self.phi_dz(z - z_prev) + self.type_emb[3])  # Delta Z_t = Z_t - Z_{t-1}
            pad.append(torch.zeros(z.shape[:2], dtype=torch.bool, device=z.device))
        return torch.cat(parts, dim=1), torch.cat(pad, dim=1)  # (B, |G|, d), (B, |G|)

    def forward(self, obs_tokens: Tensor, text_tokens: Tensor, text_mask: Tensor, z: Tensor, z_prev: Tensor) -> Tensor:
        """Logit of d_t, (B,): obs_tokens (B, S, D_o), text (B, M, D_t) with mask (B, M), z and z_prev (B, P, D_p)."""
        g, pad = self.context(obs_tokens, text_tokens, text_mask, z, z_prev)
        q = self.q_g.expand(g.shape[0], -1, -1)  # (B, 1, d)
        h_g = self.attn(q, g, key_padding_mask=pad)  # (B, 1, d)
        if self.cfg.gate_residual:
            h_g = q + h_g
        return self.mlp_g(h_g)[:, 0, 0]  # (B,)


class LocalRelevance(nn.Module):
    """omega^l = F softmax_f(MLP_omega(R)), R = H_bar + SelfAttn(H_bar), H_bar = H_v + Attn(H_v, Z, Z).

    ``relevance_width = "hpim"``: H_v is first projected to ``hpim.dim`` (``proj_v``);
    ``"video"``: the paper's form, everything at H_v's own width (``proj_v`` the identity).
    """

    def __init__(self, cfg: HPIMConfig, video_dim: int, progress_dim: int) -> None:
        super().__init__()
        if cfg.relevance_width == "video" and video_dim % cfg.heads:
            raise ValueError(
                f"hpim.relevance_width = 'video' needs the video width ({video_dim}) divisible by hpim.heads "
                f"({cfg.heads})"
            )
        d = cfg.dim if cfg.relevance_width == "hpim" else video_dim
        self.proj_v = nn.Linear(video_dim, d) if cfg.relevance_width == "hpim" else nn.Identity()
        self.proj_z = nn.Linear(progress_dim, d) if cfg.relevance_progress else None
        self.cross = _Attn(d, cfg.heads) if cfg.relevance_progress else None
        self.self_attn = _Attn(d, cfg.heads)
        self.mlp = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))

    def progress_kv(self, z: Tensor) -> tuple[Tensor, Tensor] | None:
        """The keys and values of Z_t (B, P, D_p) in the cross-attention U (None without it): the same at
        every Euler step of a chunk, so a sampler computes them once."""
        if self.cross is None or self.proj_z is None:
            return None
        return self.cross.project_kv(self.proj_z(z))

    def forward(self, h_future: Tensor, z: Tensor, z_kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """omega (B, F) from the layer's future-latent states (B, F, D_v) and Z_t (B, P, D_p) (or
        ``progress_kv(Z_t)``, ``z_kv``)."""
        h = self.proj_v(h_future)  # (B, F, d)
        if self.cross is not None and self.proj_z is not None:
            h = h + self.cross(h, self.proj_z(z) if z_kv is None else z_kv)  # H_bar = H_v + U
        r = h + self.self_attn(h, h)  # R
        rho = self.mlp(r)[..., 0]  # (B, F)
        return rho.shape[-1] * rho.softmax(dim=-1)  # omega, mean 1 over f


class HPIM(nn.Module):
    """The gate, one relevance branch per MoT layer, and the layer schedule.

    ::

        O_t tokens, L tokens, Z_t, Z_t - Z_{t-1}
                 |  phi_o, phi_L, proj      (once per frame)
              G_t --Attn(q^g)--> MLP_g --> sigmoid --> d_t (B,)
                                                        |
        layer l: H_v^l (B,F,Dv) --> LocalRelevance_l(., Z_t) --> omega^l (B,F)
                                                        |
                  beta^l = eta_l [(1 - d_t) + d_t omega^l] --> log(beta^l + eps)
                                                        |
                  added to logits[action rows, future cols] of layer l's one softmax
    """

    def __init__(
        self, cfg: HPIMConfig, num_layers: int, video_dim: int, obs_dim: int, text_dim: int, progress_dim: int
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_layers = num_layers
        self.gate_net = GlobalGate(cfg, obs_dim, text_dim, progress_dim) if cfg.gate == "learned" else None
        self.relevance = (
            nn.ModuleList(LocalRelevance(cfg, video_dim, progress_dim) for _ in range(num_layers))
            if cfg.relevance == "learned"
            else None
        )
        eta = layer_schedule(num_layers, cfg.psi, cfg.delta, cfg.nu, uniform=cfg.schedule == "uniform")
        self.register_buffer("eta", eta, persistent=False)  # (N_blk,)

    def gate_logit(
        self, obs_tokens: Tensor, text_tokens: Tensor, text_mask: Tensor, z: Tensor, z_prev: Tensor
    ) -> Tensor | None:
        """Logit of d_t (B,), or None when the gate is fixed by an ablation switch."""
        if self.gate_net is None:
            return None
        return self.gate_net(obs_tokens, text_tokens, text_mask, z, z_prev)

    def global_gate(self, obs_tokens: Tensor, text_tokens: Tensor, text_mask: Tensor, z: Tensor, z_prev: Tensor):
        """d_t in [0, 1], (B,)."""
        logit = self.gate_logit(obs_tokens, text_tokens, text_mask, z, z_prev)
        return self.gate_from_logit(logit, z.shape[0], z.device)

    def gate_from_logit(self, logit: Tensor | None, batch: int, device: torch.device) -> Tensor:
        if logit is not None:
            return torch.sigmoid(logit)
        return torch.full((batch,), 1.0 if self.cfg.gate == "one" else 0.0, device=device)

    def progress_kv(self, z: Tensor) -> list[tuple[Tensor, Tensor] | None] | None:
        """Every layer's ``LocalRelevance.progress_kv(z)``, for the Euler steps of one chunk (None without
        a learned relevance)."""
        return None if self.relevance is None else [rel.progress_kv(z) for rel in self.relevance]

    def omega(
        self, layer: int, h_future: Tensor, z: Tensor, z_kv: list[tuple[Tensor, Tensor] | None] | None = None
    ) -> Tensor:
        """omega^l (B, F); all ones for the "uniform" relevance ablation."""
        if self.relevance is None:
            return h_future.new_ones(h_future.shape[:2])
        return self.relevance[layer](h_future, z, None if z_kv is None else z_kv[layer])

    def beta(self, layer: int, omega: Tensor, d: Tensor) -> Tensor:
        """beta^l = eta_l [(1 - d_t) + d_t omega^l], (B, F)."""
        return self.eta[layer] * ((1.0 - d)[:, None] + d[:, None] * omega)

    def log_beta(self, layer: int, h_future: Tensor, z: Tensor, d: Tensor) -> Tensor:
        """log(beta^l + eps), (B, F), the additive bias on the action-query -> future-key logits."""
        return torch.log(self.beta(layer, self.omega(layer, h_future, z), d) + self.cfg.eps)


def mask_bias(allowed: Tensor) -> Tensor:
    """The attention mask as an additive bias, (B or 1, 1, L, L) float32: 0 where ``allowed`` ((L, L) or
    (B, L, L)), -inf where masked."""
    mask = allowed if allowed.dim() == 3 else allowed[None]  # (B or 1, L, L)
    bias = torch.zeros(mask.shape[0], 1, *mask.shape[1:], dtype=torch.float32, device=allowed.device)
    return bias.masked_fill(~mask[:, None], float("-inf"))


def modulation_bias(
    allowed: Tensor | None,
    log_beta: Tensor | None,
    rows: slice,
    cols: slice,
    visual_cols: slice | None = None,
    path: str = "action_future",
    log_eta: Tensor | None = None,
    base: Tensor | None = None,
) -> Tensor:
    """The additive attention bias of one layer, (B, 1, L, L): 0 where ``allowed`` ((L, L) or (B, L, L)),
    -inf where masked, plus log(beta + eps) (B, F) on [rows, cols] (action queries x future keys).

    ``path="all_future"`` adds it on every query row that may see the future keys;
    ``path="action_visual"`` also scales the action -> current-frame keys (``visual_cols``) by
    ``log_eta`` (B,), log(eta_l + eps), the layer coefficient with omega = 1 there.
    ``base``, ``mask_bias(allowed)`` computed once (or the block of its rows a caller needs, with
    ``rows`` counted inside it), replaces ``allowed``: the mask of one chunk is the same at every layer
    and Euler step. The result is the same either way: 0 + x = x where allowed, -inf + x = -inf elsewhere.
    """
    if base is None:
        if allowed is None:
            raise ValueError("modulation_bias needs allowed or base")
        base = mask_bias(allowed)
    if log_beta is None:
        return base
    bias = base.to(log_beta.dtype).expand(log_beta.shape[0], -1, -1, -1).clone()  # (B, 1, L, L)
    if path == "all_future":
        bias[:, 0, :, cols] += log_beta[:, None, :]
    else:
        bias[:, 0, rows, cols] += log_beta[:, None, :]
        if path == "action_visual" and visual_cols is not None and log_eta is not None:
            bias[:, 0, rows, visual_cols] += log_eta[:, None, None]
    return bias
