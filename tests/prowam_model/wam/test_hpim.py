"""HPIM identities: the layer schedule, omega's mean, d_t = 0, where the bias lands, the gate loss."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from wam_helpers import random_batch, random_wam

from prowam_model.wam.hpim import HPIM, HPIMConfig, LocalRelevance, _Attn, layer_schedule, mask_bias, modulation_bias
from prowam_model.wam.joint_wam import gate_loss
from prowam_model.wam.mot import Layout, MoTLayer, joint_mask, shared_attention

LAYOUT = Layout(context=7, current=4, future=8, action=5)


def test_layer_schedule_matches_the_formula_at_first_middle_and_last_layer() -> None:
    psi, delta, nu = 1.0, 0.1, 1.0
    eta = layer_schedule(5, psi, delta, nu)
    assert eta[0].item() == pytest.approx(delta)
    assert eta[2].item() == pytest.approx(psi)  # sin(pi * 2 / 4) = 1
    assert eta[4].item() == pytest.approx(delta)
    assert eta[1].item() == pytest.approx(delta + (psi - delta) * math.sin(math.pi / 4))
    sharp = layer_schedule(4, 0.8, 0.2, 3.0)  # the middle of N = 4 falls between layers 1 and 2
    assert sharp[1].item() == pytest.approx(0.2 + 0.6 * math.sin(math.pi / 3) ** 3)
    uniform = layer_schedule(5, psi, delta, nu, uniform=True)
    assert torch.allclose(uniform, torch.full((5,), eta.mean().item()))
    assert torch.allclose(layer_schedule(2, psi, delta, nu), torch.tensor([delta, delta]))


def test_omega_averages_to_one_over_future_latents() -> None:
    torch.manual_seed(0)
    branch = LocalRelevance(HPIMConfig(dim=16, heads=2), video_dim=24, progress_dim=12)
    omega = branch(torch.randn(3, 10, 24) * 3.0, torch.randn(3, 8, 12))
    assert omega.shape == (3, 10)
    assert torch.allclose(omega.mean(-1), torch.ones(3), atol=1e-6)
    assert (omega > 0).all() and omega.std() > 1e-3  # not trivially uniform


@pytest.mark.parametrize("residual", [False, True])
def test_global_gate_is_the_papers_attention_without_the_query_residual(residual: bool) -> None:
    """eq. hpim_global_gate: d_t = sigmoid(MLP_g(Attn(Q = q^g, K = V = G_t))); gate_residual adds q^g."""
    torch.manual_seed(0)
    gate = _hpim(gate_residual=residual).gate_net
    torch.nn.init.normal_(gate.q_g, std=1.0)  # a query far from zero, so the residual shows
    obs, text, z, z_prev = torch.randn(3, 4, 6), torch.randn(3, 5, 10), torch.randn(3, 2, 12), torch.randn(3, 2, 12)
    mask = torch.tensor([[True] * 5, [True] * 3 + [False] * 2, [True] * 4 + [False]])
    g, pad = gate.context(obs, text, mask, z, z_prev)  # G_t (B, S + M + 2P, d)
    q = gate.q_g.expand(3, -1, -1)
    attn = gate.attn(q, g, key_padding_mask=pad)  # (B, 1, d)
    expected = gate.mlp_g(q + attn if residual else attn)[:, 0, 0]
    torch.testing.assert_close(gate(obs, text, mask, z, z_prev), expected)
    other = gate.mlp_g(attn if residual else q + attn)[:, 0, 0]
    assert (gate(obs, text, mask, z, z_prev) - other).abs().max() > 1e-3  # the two forms differ


def test_relevance_at_the_video_width_is_the_papers_h_bar() -> None:
    """eq. hpim_progress_conditioned_future: H_bar = H_v + Attn(H_v, Z, Z), R = H_bar + SelfAttn(H_bar) at H_v's
    own width with relevance_width = "video"; "hpim" projects H_v to hpim.dim first."""
    torch.manual_seed(0)
    video = LocalRelevance(HPIMConfig(dim=16, heads=2, relevance_width="video"), video_dim=24, progress_dim=12)
    hpim = LocalRelevance(HPIMConfig(dim=16, heads=2), video_dim=24, progress_dim=12)
    assert isinstance(video.proj_v, torch.nn.Identity) and video.proj_z.out_features == 24
    assert hpim.proj_v.out_features == 16 and hpim.proj_z.out_features == 16
    h_v, z = torch.randn(3, 10, 24) * 3.0, torch.randn(3, 8, 12)
    h_bar = h_v + video.cross(h_v, video.proj_z(z))  # (B, F, D_v)
    r = h_bar + video.self_attn(h_bar, h_bar)
    expected = 10 * video.mlp(r)[..., 0].softmax(dim=-1)  # F softmax_f(MLP_omega(R))
    torch.testing.assert_close(video(h_v, z), expected)
    assert torch.allclose(video(h_v, z).mean(-1), torch.ones(3), atol=1e-6)
    with pytest.raises(ValueError, match=r"video width \(25\) divisible by hpim.heads \(2\)"):
        LocalRelevance(HPIMConfig(dim=16, heads=2, relevance_width="video"), video_dim=25, progress_dim=12)


def _hpim(**overrides: object) -> HPIM:
    cfg = dataclasses.replace(HPIMConfig(dim=16, heads=2), **overrides)
    return HPIM(cfg, num_layers=5, video_dim=24, obs_dim=6, text_dim=10, progress_dim=12)


def test_with_zero_gate_and_uniform_schedule_the_modulation_is_log_eta_on_future_keys() -> None:
    torch.manual_seed(1)
    hpim = _hpim(schedule="uniform")
    allowed = joint_mask(LAYOUT)
    eta = hpim.eta[2].item()
    d = torch.zeros(2)
    h_fut, z = torch.randn(2, LAYOUT.future, 24), torch.randn(2, 8, 12)
    log_beta = hpim.log_beta(2, h_fut, z, d)
    assert torch.allclose(log_beta, torch.full_like(log_beta, math.log(eta + hpim.cfg.eps)))
    bias = modulation_bias(allowed, log_beta, LAYOUT.action_rows, LAYOUT.future_cols)
    expected = torch.zeros(1, 1, LAYOUT.total, LAYOUT.total)
    expected[..., LAYOUT.action_rows, LAYOUT.future_cols] = math.log(eta + hpim.cfg.eps)
    expected = expected.masked_fill(~allowed, float("-inf"))
    assert torch.equal(bias, expected.expand_as(bias))
    # ... so the attention equals the unmodulated one with log(eta) added to the future keys.
    layer = MoTLayer(16, 2, 2)
    q, k, v = torch.randn(3, 2, 2, LAYOUT.total, 8).unbind(0)
    out, weights = shared_attention(q, k, v, bias)
    base = modulation_bias(allowed, None, LAYOUT.action_rows, LAYOUT.future_cols)
    logits = q @ k.transpose(-1, -2) / math.sqrt(8) + base
    logits[..., LAYOUT.action_rows, LAYOUT.future_cols] += math.log(eta)
    assert torch.allclose(weights, logits.softmax(-1), atol=1e-4)
    del layer


def test_only_action_query_to_future_key_logits_change() -> None:
    torch.manual_seed(2)
    hpim = _hpim()
    allowed = joint_mask(LAYOUT)
    d = torch.tensor([0.3, 0.9])
    log_beta = hpim.log_beta(1, torch.randn(2, LAYOUT.future, 24), torch.randn(2, 8, 12), d)
    bias = modulation_bias(allowed, log_beta, LAYOUT.action_rows, LAYOUT.future_cols)
    base = modulation_bias(allowed, None, LAYOUT.action_rows, LAYOUT.future_cols).expand_as(bias)
    changed = (bias != base).any(0)[0]  # (L, L)
    where = torch.zeros_like(changed)
    where[LAYOUT.action_rows, LAYOUT.future_cols] = True
    assert torch.equal(changed, where)
    q, k, v = torch.randn(3, 2, 2, LAYOUT.total, 8).unbind(0)
    _, w_mod = shared_attention(q, k, v, bias)
    _, w_base = shared_attention(q, k, v, base)
    video_rows = slice(0, LAYOUT.video)
    assert torch.equal(w_mod[..., video_rows, :], w_base[..., video_rows, :])  # non-action queries untouched
    assert not torch.allclose(w_mod[..., LAYOUT.action_rows, :], w_base[..., LAYOUT.action_rows, :])
    # one softmax over all keys: action rows still sum to 1 and masked keys stay at 0
    assert torch.allclose(w_mod.sum(-1), torch.ones(2, 2, LAYOUT.total), atol=1e-6)
    assert (w_mod[..., ~allowed] == 0).all()


def test_in_the_full_model_video_attention_rows_are_identical_with_and_without_modulation() -> None:
    model = random_wam()
    batch = random_batch()
    cur = model.latents.encode(batch.image[:, None])[:, 0]
    layout = model.layout(batch.text.shape[1])
    allowed = model.allowed(layout, batch.text_mask)
    ctx = model.context_tokens(batch, cur, batch.z)
    noisy_v = torch.randn(3, layout.future, model.latents.channels)
    noisy_a = torch.randn(3, 6, 3)
    sigma = torch.full((3,), 0.5)
    d = torch.tensor([0.2, 0.8, 1.0])
    v_mod, a_mod, w_mod = model.velocities(ctx, noisy_v, noisy_a, sigma, sigma, layout, allowed, batch.z, d, True)
    hpim = model.hpim
    model.hpim = None  # the same weights, unmodulated
    v_base, a_base, w_base = model.velocities(ctx, noisy_v, noisy_a, sigma, sigma, layout, allowed, batch.z, d, True)
    model.hpim = hpim
    rows = slice(0, layout.video)
    for wm, wb in zip(w_mod, w_base, strict=True):
        assert torch.allclose(wm[..., rows, :], wb[..., rows, :], atol=1e-6)
    assert torch.allclose(v_mod, v_base, atol=1e-6)  # video never attends to actions
    assert not torch.allclose(a_mod, a_base, atol=1e-4)
    # padded text keys get no attention from anyone
    for wm in w_mod:
        assert (wm[1, :, :, 4:6] == 0).all()


def test_gate_loss_ignores_invalid_frames() -> None:
    logit = torch.tensor([2.0, -1.0, 0.5, 3.0])
    target = torch.tensor([1.0, 0.0, 1.0, 0.0])
    valid = torch.tensor([True, True, False, False])
    loss = gate_loss(logit, target, valid)
    p = torch.sigmoid(logit[:2])
    hand = -(torch.log(p[0]) + torch.log(1 - p[1])) / 2
    assert loss.item() == pytest.approx(hand.item(), rel=1e-6)
    flipped = gate_loss(logit, torch.tensor([1.0, 0.0, 0.0, 1.0]), valid)
    assert flipped.item() == pytest.approx(loss.item(), rel=1e-7)
    assert gate_loss(logit, target, torch.zeros(4, dtype=torch.bool)).item() == 0.0


def test_every_variant_and_ablation_switch_trains_and_samples() -> None:
    batch = random_batch()
    cases = [("prowam", {}), ("no_hpim", {}), ("action_only", {}), ("joint", {})]
    cases += [("prowam", {k: v}) for k, v in [
        ("gate", "one"), ("gate", "zero"), ("relevance", "uniform"), ("schedule", "uniform"), ("use_delta_z", False),
        ("gate_progress", False), ("relevance_progress", False), ("path", "action_visual"), ("path", "all_future"),
        ("gate_supervision", False), ("gate_residual", False), ("relevance_width", "video"),
    ]]  # fmt: skip
    for variant, switch in cases:
        model = random_wam(variant, **switch)
        out = model(batch, generator=torch.Generator().manual_seed(0))
        assert torch.isfinite(out.loss), (variant, switch)
        out.loss.backward()
        grads = [p.grad for p in model.action_head.parameters()]
        assert all(g is not None and g.abs().sum() > 0 for g in grads), (variant, switch)
        actions, latents, d = model.sample(batch, generator=torch.Generator().manual_seed(0))
        assert actions.shape == (3, 6, 3) and latents.shape == (3, 8, 48) and d.shape == (3,)
        assert ("gate" in out.parts) == (variant == "prowam" and switch.get("gate", "learned") == "learned")
        if variant == "prowam" and switch.get("gate_supervision") is False:
            assert out.loss.item() == pytest.approx((out.parts["act"] + out.parts["vid"]).item(), rel=1e-6)


def test_hpim_config_rejects_conflicting_values_naming_both() -> None:
    with pytest.raises(ValueError, match=r"delta \(0.5\) <= hpim.psi \(0.2\)"):
        HPIMConfig(psi=0.2, delta=0.5)
    with pytest.raises(ValueError, match=r"hpim.dim \(30\) must be divisible by hpim.heads \(4\)"):
        HPIMConfig(dim=30, heads=4)
    with pytest.raises(ValueError, match="hpim.path must be one of"):
        HPIMConfig(path="everywhere")
    with pytest.raises(ValueError, match="hpim.relevance_width must be one of"):
        HPIMConfig(relevance_width="mot")


@pytest.mark.parametrize("path", ["action_future", "all_future", "action_visual"])
def test_the_bias_from_a_precomputed_mask_is_the_same_bitwise(path: str) -> None:
    """A sampler builds the mask's bias once per chunk (``mask_bias``) and every layer's bias from it: the
    result equals the bias built from the boolean mask, bit for bit, also for the sampled rows alone."""
    torch.manual_seed(3)
    allowed = joint_mask(LAYOUT)[None].repeat(2, 1, 1)
    allowed[1, :, 1] = False  # a padded text key in the second sample
    log_beta, log_eta = torch.randn(2, LAYOUT.future), torch.randn(2)
    args = (LAYOUT.action_rows, LAYOUT.future_cols, LAYOUT.current_cols, path, log_eta)
    plain = modulation_bias(allowed, log_beta, *args)
    assert torch.equal(modulation_bias(None, log_beta, *args, base=mask_bias(allowed)), plain)
    sampled = slice(LAYOUT.context, LAYOUT.total)  # the future and action rows, what the KV-cached step computes
    rows = slice(LAYOUT.future, LAYOUT.future + LAYOUT.action)  # the action rows inside that block
    base_rows = mask_bias(allowed)[:, :, sampled]
    rows_only = modulation_bias(None, log_beta, rows, *args[1:], base=base_rows)
    assert torch.equal(rows_only, plain[:, :, sampled])
    assert torch.isinf(plain).any() and (plain[:, 0, LAYOUT.action_rows, LAYOUT.future_cols] != 0).all()
    with pytest.raises(ValueError, match="needs allowed or base"):
        modulation_bias(None, log_beta, *args)


def test_the_written_out_attention_equals_torch_multihead_attention() -> None:
    """``_Attn`` keeps ``nn.MultiheadAttention``'s weights but not its forward: the same output, with a key
    padding mask and with keys and values projected once (``project_kv``)."""
    torch.manual_seed(5)
    attn = _Attn(16, 2)
    q, kv = torch.randn(3, 5, 16), torch.randn(3, 7, 16)
    pad = torch.zeros(3, 7, dtype=torch.bool)
    pad[1, 4:] = True
    kv_n = attn.norm_kv(kv)
    expected, _ = attn.attn(attn.norm_q(q), kv_n, kv_n, key_padding_mask=pad, need_weights=False)
    torch.testing.assert_close(attn(q, kv, key_padding_mask=pad), expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(attn(q, attn.project_kv(kv)), attn(q, kv), rtol=0, atol=0)
    other = attn(q, kv)
    assert (other - expected).abs().max() > 1e-3  # the mask matters: the comparison can fail
