"""The Mixture-of-Transformers: the joint mask, the shared attention and what each token can see."""

from __future__ import annotations

import math

import pytest
import torch

from prowam_model.wam.mot import Layout, MoT, joint_mask, shared_attention, timestep_embedding

LAYOUT = Layout(context=5, current=2, future=4, action=3)


def _bias(mask: torch.Tensor) -> torch.Tensor:
    return torch.zeros(mask.shape).masked_fill(~mask, float("-inf"))[None, None]  # (1, 1, L, L)


def test_layout_slices_tile_the_sequence() -> None:
    cols = [LAYOUT.context_cols, LAYOUT.future_cols, LAYOUT.action_rows]
    assert [s.start for s in cols] == [0, 5, 9] and [s.stop for s in cols] == [5, 9, 12]
    assert LAYOUT.current_cols == slice(3, 5) and LAYOUT.total == 12 and LAYOUT.video == 9


@pytest.mark.parametrize("sees_future", [True, False])
def test_joint_mask(sees_future: bool) -> None:
    m = joint_mask(LAYOUT, action_sees_future=sees_future)
    c, v = LAYOUT.context_cols, LAYOUT.future_cols
    a = LAYOUT.action_rows
    assert m[c, c].all() and not m[c, v].any() and not m[c, a].any()  # the context never sees futures or actions
    assert m[v, c].all() and m[v, v].all() and not m[v, a].any()  # futures: context and futures
    assert m[a, c].all() and m[a, a].all()
    assert bool(m[a, v].all()) is sees_future and bool(m[a, v].any()) is sees_future  # the action -> future path


def test_shared_attention_is_softmax_attention() -> None:
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 6, 4, generator=g) for _ in range(3))
    bias = torch.randn(2, 1, 6, 6, generator=g)
    out, w = shared_attention(q, k, v, bias)
    ref = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(4) + bias, dim=-1)
    torch.testing.assert_close(w, ref)
    torch.testing.assert_close(out, ref @ v)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 3, 6))


def test_timestep_embedding_is_sinusoidal() -> None:
    e = timestep_embedding(torch.tensor([0.0, 0.5]), 8)
    assert e.shape == (2, 8)
    torch.testing.assert_close(e[0], torch.tensor([1.0] * 4 + [0.0] * 4))  # cos 0, sin 0


def _run(mot: MoT, h_video: torch.Tensor, h_action: torch.Tensor, mask: torch.Tensor) -> tuple:
    sigma_v, sigma_a = torch.tensor([[0.0, 0.7]]), torch.tensor([0.3])
    return mot(h_video, h_action, sigma_v, sigma_a, LAYOUT, lambda layer, hf: _bias(mask), return_weights=True)


@pytest.mark.parametrize("sees_future", [True, False])
def test_masked_tokens_do_not_reach_the_outputs(sees_future: bool) -> None:
    """Changing the actions never changes the video stream; changing the futures changes the actions
    exactly when the action -> future path is open."""
    torch.manual_seed(0)
    mot = MoT(dim=8, heads=2, ffn_mult=2, layers=3).eval()
    with torch.no_grad():  # adaLN-zero starts every residual branch closed: open them
        for name, p in mot.named_parameters():
            if "modulation" in name:
                p.normal_(0.0, 0.5)
    mask = joint_mask(LAYOUT, action_sees_future=sees_future)
    h_v, h_a = torch.randn(1, LAYOUT.video, 8), torch.randn(1, LAYOUT.action, 8)
    out_v, out_a, weights = _run(mot, h_v, h_a, mask)
    assert out_v.shape == h_v.shape and out_a.shape == h_a.shape and len(weights) == 3
    assert (weights[0][..., ~mask] == 0).all()
    out_v2, _, _ = _run(mot, h_v, torch.randn(1, LAYOUT.action, 8), mask)
    torch.testing.assert_close(out_v2, out_v)
    h_v3 = h_v.clone()
    h_v3[:, LAYOUT.future_cols] += torch.randn(1, LAYOUT.future, 8)  # not a constant: LayerNorm removes those
    out_v3, out_a3, _ = _run(mot, h_v3, h_a, mask)
    torch.testing.assert_close(out_v3[:, LAYOUT.context_cols], out_v[:, LAYOUT.context_cols])  # first-frame causal
    assert torch.allclose(out_a3, out_a) is not sees_future


def test_width_must_divide_into_heads() -> None:
    with pytest.raises(ValueError, match="width 10 must be divisible by heads 4"):
        MoT(dim=10, heads=4, ffn_mult=2, layers=1)
