"""The SS-DTPE objectives against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from prowam_model.progress.losses import loss_ord, loss_sem, loss_temp, ss_dtpe_loss
from prowam_model.progress.ss_dtpe import SSDTPEConfig


def test_loss_ord_zero_on_monotone_and_mean_violation_on_reversed() -> None:
    up = torch.tensor([[1.0, 1.5, 1.5, 3.0]])
    assert loss_ord(up, torch.ones(1, 3, dtype=torch.bool)).item() == 0.0
    down = torch.tensor([[4.0, 3.0, 1.0, 0.5], [1.0, 2.0, 1.0, 9.0]])
    pair_valid = torch.tensor([[True, True, True], [True, False, False]])
    # valid pairs: 4-3=1, 3-1=2, 1-0.5=0.5, max(0, 1-2)=0 -> mean 3.5 / 4
    assert loss_ord(down, pair_valid).item() == pytest.approx(3.5 / 4)
    assert loss_ord(down, torch.zeros(2, 3, dtype=torch.bool)).item() == 0.0


def test_loss_sem_is_masked_soft_cross_entropy() -> None:
    logits = torch.tensor([[1.0, 2.0, 0.5], [0.0, -1.0, 3.0], [5.0, 5.0, 5.0]])
    target = torch.tensor([[0.25, 0.75, 0.0], [0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, False], [True, True, True], [True, True, True]])
    valid = torch.tensor([True, True, False])
    # row 0: softmax over the first two positions only
    z0 = math.log(math.exp(1.0) + math.exp(2.0))
    ce0 = -(0.25 * (1.0 - z0) + 0.75 * (2.0 - z0))
    z1 = math.log(math.exp(0.0) + math.exp(-1.0) + math.exp(3.0))
    ce1 = -(0.2 * (0.0 - z1) + 0.3 * (-1.0 - z1) + 0.5 * (3.0 - z1))
    assert loss_sem(logits, target, mask, valid).item() == pytest.approx((ce0 + ce1) / 2, rel=1e-6)
    # -inf at masked positions (as SSDTPE.prefix_logits returns them) gives the same value and finite grads
    x = logits.masked_fill(~mask, float("-inf")).requires_grad_()
    loss = loss_sem(x, target, mask, valid)
    loss.backward()
    assert loss.item() == pytest.approx((ce0 + ce1) / 2, rel=1e-6)
    assert x.grad is not None and torch.isfinite(x.grad).all() and (x.grad[2] == 0).all()


def test_loss_sem_without_valid_frames_is_zero() -> None:
    logits = torch.full((2, 3), float("-inf"), requires_grad=True)
    loss = loss_sem(logits, torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.bool), torch.zeros(2, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and logits.grad is not None and torch.isfinite(logits.grad).all()


# Eight frames: episode 0 (t 0..2, plus an invalid t = 3), episode 1 (t 0..2), and a lone
# episode-2 frame that has no neighbour (so it is not an anchor, only a candidate).
EPISODE = torch.tensor([0, 0, 0, 1, 1, 1, 2, 0])
T = torch.tensor([0, 1, 2, 0, 1, 2, 5, 3])
R = torch.tensor([0.0, 0.5, 1.0, 0.0, 0.5, 1.0, 0.9, 1.0])
VALID = torch.tensor([True, True, True, True, True, True, True, False])
DELTA_NEG, DELTA_R, TAU = 1, 0.3, 0.5
# anchor: (positive, candidate set B_t) with delta_neg = 1, delta_r = 0.3, written out by hand
BY_HAND = {
    0: (1, [1, 2, 4, 5, 6]),  # t+ = t1; same ep |k-t|>1: t2; other: r .5, 1 (ep1), .9 (ep2)
    1: (2, [2, 3, 5, 6]),  # t+ = t2; no same-ep negative; other: r 0, 1, .9
    2: (1, [1, 0, 3, 4]),  # t+1 is invalid -> t-1; same ep: t0; other: r 0, .5 (not .9 or 1)
    3: (4, [4, 5, 1, 2, 6]),
    4: (5, [5, 0, 2, 6]),
    5: (4, [4, 3, 0, 1]),
}


def test_loss_temp_matches_hand_written_candidate_sets() -> None:
    torch.manual_seed(0)
    u = torch.nn.functional.normalize(torch.randn(8, 4), dim=-1)
    sim = (u @ u.T / TAU).tolist()
    terms = []
    for anchor, (pos, cands) in BY_HAND.items():
        denominator = sum(math.exp(sim[anchor][k]) for k in cands)
        terms.append(-math.log(math.exp(sim[anchor][pos]) / denominator))
    expected = sum(terms) / len(terms)
    got = loss_temp(u, EPISODE, T, R, VALID, TAU, DELTA_NEG, DELTA_R)
    assert got.item() == pytest.approx(expected, rel=1e-5)


def test_loss_temp_without_anchors_is_zero_and_finite() -> None:
    u = torch.nn.functional.normalize(torch.randn(3, 4), dim=-1).requires_grad_()
    loss = loss_temp(
        u,
        torch.tensor([0, 1, 2]),
        torch.zeros(3, dtype=torch.long),
        torch.zeros(3),
        torch.ones(3, dtype=torch.bool),
        0.1,
        8,
        0.2,
    )
    loss.backward()
    assert loss.item() == 0.0 and u.grad is not None and torch.isfinite(u.grad).all()


def test_ss_dtpe_loss_weights_and_switches() -> None:
    parts = {"sem": torch.tensor(1.0), "ord": torch.tensor(2.0), "temp": torch.tensor(3.0)}
    cfg = SSDTPEConfig(lambda_ord=0.2, lambda_temp=0.5)
    assert ss_dtpe_loss(parts, cfg).item() == pytest.approx(1.0 + 0.4 + 1.5)
    assert ss_dtpe_loss(parts, SSDTPEConfig(use_ord=False)).item() == pytest.approx(1.0 + 3.0)
    assert ss_dtpe_loss({"temp": parts["temp"]}, SSDTPEConfig(use_sem=False, use_ord=False)).item() == 3.0
    with pytest.raises(ValueError, match="'ord'"):
        ss_dtpe_loss({"sem": parts["sem"], "temp": parts["temp"]}, cfg)
