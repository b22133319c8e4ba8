"""SS-DTPE training objectives (paper: L_sem, L_ord (eq:order_loss), L_temp (eq:temporal_loss), eq:ss_dtpe_loss).

Pure functions on tensors; the model's heads (``SSDTPE.prefix_logits``,
``expected_position``, ``temporal_embedding``) produce their inputs. Every loss averages
over what is valid and returns a graph-connected 0 (never NaN) when nothing is.

Data-parallel training passes two keyword arguments (``train_progress`` does): ``mean``,
the masked mean to use (``distributed.global_masked_mean``: over the valid frames of every
rank), and, for ``loss_temp``, ``keys``: the candidate frames of the whole global batch
(``all_gather_cat`` of every rank's frames), so each local anchor sees exactly the
candidates it would see in one process. The defaults are the single-process losses.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from prowam_model.progress.ss_dtpe import SSDTPEConfig


def _masked_mean(values: Tensor, keep: Tensor) -> Tensor:
    """Mean of ``values`` where ``keep``; 0 when nothing is kept. ``where`` keeps NaN/inf out of the grads."""
    kept = torch.where(keep, values, torch.zeros_like(values))
    return kept.sum() / keep.sum().clamp(min=1).to(values.dtype)


MaskedMean = Callable[[Tensor, Tensor], Tensor]  # (values, keep) -> scalar, as _masked_mean


def loss_sem(logits: Tensor, target: Tensor, mask: Tensor, valid: Tensor, *, mean: MaskedMean = _masked_mean) -> Tensor:
    """Semantic progress alignment: -1/|V| sum_{t in V} sum_j y_tj log pi_tj.

    logits (N, M), target y (N, M) (the label-prefix Gaussian soft target), mask (N, M) bool
    (True = a real prefix position j <= M of that frame's task), valid (N,) bool. pi is the
    softmax over the masked positions only. Frames without any masked position are skipped.
    """
    mask = mask.to(torch.bool)
    use = valid.to(torch.bool) & mask.any(-1)  # (N,)
    x = logits.masked_fill(~mask, float("-inf"))  # (N, M)
    x = torch.where(use.unsqueeze(-1), x, torch.zeros_like(x))  # (N, M) unused rows made finite
    log_pi = x.log_softmax(-1).masked_fill(~mask, 0.0)  # (N, M)
    per_frame = -(target * log_pi).sum(-1)  # (N,)
    return mean(per_frame, use)


def loss_ord(s_hat: Tensor, pair_valid: Tensor, *, mean: MaskedMean = _masked_mean) -> Tensor:
    """Order consistency: mean over valid adjacent pairs (t, t+1) of max(0, s_t - s_{t+1}).

    s_hat (B, W) expected prefix positions; pair_valid (B, W-1) bool, False across episode
    boundaries and padding.
    """
    violation = (s_hat[:, :-1] - s_hat[:, 1:]).clamp(min=0.0)  # (B, W-1)
    return mean(violation, pair_valid.to(torch.bool))


class TempKeys(NamedTuple):
    """The candidate frames of ``loss_temp`` (K of them): the same fields as its anchors."""

    u: Tensor  # (K, Dz) unit vectors
    episode: Tensor  # (K,) long
    t: Tensor  # (K,) long
    r: Tensor  # (K,) float
    valid: Tensor  # (K,) bool


def loss_temp(
    u: Tensor,
    episode: Tensor,
    t: Tensor,
    r: Tensor,
    valid: Tensor,
    tau_c: float,
    delta_neg: int,
    delta_r: float,
    *,
    keys: TempKeys | None = None,
    mean: MaskedMean = _masked_mean,
) -> Tensor:
    """Temporal structure InfoNCE: -mean_t log(exp(u_t.u_t+ / tau) / sum_{k in B_t} exp(u_t.u_k / tau)).

    u (N, Dz) unit vectors; episode (N,) long (unique per episode in the batch); t (N,) long
    frame index; r (N,) float normalised progress t / (T - 1); valid (N,) bool.
    Positive t+: the valid frame of the same episode at t + 1, else at t - 1; anchors with
    neither are skipped. Candidates B_t = {t+} U {same episode, |k - t| > delta_neg} U
    {other episodes, |r_k - r_t| > delta_r}, valid frames only.

    ``keys`` (default: the N frames themselves) are the frames positives and candidates
    are drawn from; they must include the anchors' own frames (data-parallel: every
    rank's frames in rank order, the anchors being this rank's). ``mean`` averages the
    per-anchor terms (see the module docstring).
    """
    if keys is None:
        keys = TempKeys(u, episode, t, r, valid)
    n = u.shape[0]
    valid = valid.to(torch.bool)
    k_valid = keys.valid.to(torch.bool)
    sim = u @ keys.u.T / tau_c  # (N, K)
    same = episode[:, None] == keys.episode[None, :]  # (N, K)
    both = valid[:, None] & k_valid[None, :]  # (N, K)
    dt = keys.t[None, :] - t[:, None]  # (N, K) k - t
    nxt = same & both & (dt == 1)  # (N, K)
    prv = same & both & (dt == -1)  # (N, K)
    pos_mask = torch.where(nxt.any(1, keepdim=True), nxt, prv)  # (N, K)
    anchor = valid & pos_mask.any(1)  # (N,)
    pos_idx = pos_mask.to(torch.uint8).argmax(1)  # (N,) first positive (0 for skipped rows)
    far_r = (keys.r[None, :] - r[:, None]).abs() > delta_r  # (N, K)
    negatives = (same & (dt.abs() > delta_neg)) | (~same & far_r)  # (N, K)
    cand = (negatives & k_valid[None, :]).clone()  # (N, K)
    cand[torch.arange(n, device=u.device), pos_idx] = True  # every row keeps >= 1 finite logit
    log_denominator = sim.masked_fill(~cand, float("-inf")).logsumexp(1)  # (N,)
    positive = sim.gather(1, pos_idx.unsqueeze(1)).squeeze(1)  # (N,)
    return mean(log_denominator - positive, anchor)


def ss_dtpe_loss(parts: dict[str, Tensor], cfg: SSDTPEConfig) -> Tensor:
    """L_SS-DTPE = L_sem + lambda_ord L_ord + lambda_temp L_temp, each term only where its use_* switch is on.

    ``parts`` maps "sem", "ord", "temp" to the scalar losses above; keys of switched-off
    terms may be missing.
    """
    terms = (("sem", cfg.use_sem, 1.0), ("ord", cfg.use_ord, cfg.lambda_ord), ("temp", cfg.use_temp, cfg.lambda_temp))
    total: Tensor | None = None  # stays None when every objective is off: a zero below
    for name, on, weight in terms:
        if not on:
            continue
        if name not in parts:
            raise ValueError(f"ss_dtpe_loss: use_{name} is on but parts has no {name!r} (got {sorted(parts)})")
        term = weight * parts[name]
        total = term if total is None else total + term
    if total is None:  # no objective: nothing trains the encoder (the trainer skips its steps)
        return sum((0.0 * v for v in parts.values()), torch.zeros(()))
    return total
