"""Contract tests for the SS-DTPE model: recurrence, state handling, heads, config."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
import torch.nn.functional as F

from prowam_model.progress.losses import loss_ord, loss_sem, loss_temp, ss_dtpe_loss
from prowam_model.progress.ss_dtpe import AGGREGATORS, SSDTPE, ProgressState, SSDTPEConfig

A, M = 3, 5


def tiny_cfg(**overrides: object) -> SSDTPEConfig:
    base: dict[str, object] = dict(
        hidden=16,
        heads=2,
        ffn_mult=2,
        progress_tokens=3,
        mamba_state=4,
        obs_channels=8,
        obs_downsample=8,
        image_size=(16, 16),
        text_dim=12,
        temp_dim=8,
        transformer_context=3,
        delta_neg=2,
    )
    base.update(overrides)
    return SSDTPEConfig.cpu_preset(**base)


def make_model(**overrides: object) -> SSDTPE:
    torch.manual_seed(0)
    return SSDTPE(tiny_cfg(**overrides), action_dim=A)


def make_batch(cfg: SSDTPEConfig, b: int, w: int, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    h, wd = cfg.image_size
    is_first = torch.zeros(b, w, dtype=torch.bool)
    is_first[:, 0] = True
    text_mask = torch.ones(b, M, dtype=torch.bool)
    text_mask[0, 3:] = False  # a shorter instruction in row 0
    t = torch.arange(w).float().expand(b, w)
    return dict(
        images=torch.rand(b, w, 3, h, wd, generator=g),
        prev_actions=torch.randn(b, w, A, generator=g),
        is_first=is_first,
        text_tokens=torch.randn(b, M, cfg.text_dim, generator=g),
        text_mask=text_mask,
        t_norm=cfg.normalise_time(t),
    )


def window(batch: dict[str, torch.Tensor], sl: slice) -> dict[str, torch.Tensor]:
    out = dict(batch)
    for key in ("images", "prev_actions", "is_first", "t_norm"):
        out[key] = batch[key][:, sl]
    return out


VARIANTS = [dict(aggregator=a) for a in AGGREGATORS] + [dict(inputs="time_only"), dict(ffn_residual=True)]
IDS = [*AGGREGATORS, "time_only", "ffn_residual"]


@pytest.mark.parametrize("overrides", VARIANTS, ids=IDS)
def test_step_frame_by_frame_equals_forward(overrides: dict[str, object]) -> None:
    model = make_model(**overrides)
    batch = make_batch(model.cfg, b=2, w=5)
    with torch.no_grad():
        z, final = model(**batch, state=model.initial_state(2))
        state = model.initial_state(2)
        for i in range(5):
            zi, state = model.step(
                batch["images"][:, i],
                batch["prev_actions"][:, i],
                batch["is_first"][:, i],
                batch["text_tokens"],
                batch["text_mask"],
                batch["t_norm"][:, i],
                state,
            )
            torch.testing.assert_close(zi, z[:, i], rtol=0, atol=1e-6)
    assert z.shape == (2, 5, model.cfg.progress_tokens, model.cfg.hidden)
    torch.testing.assert_close(state.z, final.z, rtol=0, atol=1e-6)


@pytest.mark.parametrize("overrides", VARIANTS, ids=IDS)
def test_reset_makes_episodes_independent(overrides: dict[str, object]) -> None:
    model = make_model(**overrides)
    both = make_batch(model.cfg, b=2, w=7)
    both["is_first"][:, 4] = True  # episode 2 starts at frame 4
    ep2 = window(both, slice(4, 7))
    with torch.no_grad():
        z_both, _ = model(**both, state=model.initial_state(2))
        z_alone, _ = model(**ep2, state=model.initial_state(2))
    torch.testing.assert_close(z_both[:, 4:], z_alone, rtol=0, atol=1e-6)
    assert not torch.allclose(z_both[:, 3], z_both[:, 4])


@pytest.mark.parametrize("overrides", VARIANTS, ids=IDS)
def test_truncated_backprop_windows_equal_one_window(overrides: dict[str, object]) -> None:
    model = make_model(**overrides)
    batch = make_batch(model.cfg, b=2, w=6)
    z_full, s_full = model(**batch, state=model.initial_state(2))
    z1, s1 = model(**window(batch, slice(0, 3)), state=model.initial_state(2))
    z2, s2 = model(**window(batch, slice(3, 6)), state=s1.detach())
    assert not s1.detach().z.requires_grad
    torch.testing.assert_close(torch.cat([z1, z2], 1), z_full, rtol=0, atol=1e-6)
    torch.testing.assert_close(s2.z, s_full.z, rtol=0, atol=1e-6)


def test_reset_restores_initial_state_of_masked_rows_only() -> None:
    model = make_model()
    batch = make_batch(model.cfg, b=3, w=2)
    with torch.no_grad():
        _, state = model(**batch, state=model.initial_state(3))
        init = model.initial_state(3)
        out = state.reset(torch.tensor([True, False, True]))
    for name in ("z", "h", "conv"):
        value, ref, old = getattr(out, name), getattr(init, name), getattr(state, name)
        torch.testing.assert_close(value[[0, 2]], ref[[0, 2]])
        torch.testing.assert_close(value[1], old[1])
    assert state.h is not None and state.h.shape == (3, 3, 2 * 16, 4)
    assert state.conv is not None and state.conv.shape == (3, 3, 2 * 16, 3)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        state.reset(torch.tensor([True]))


def test_first_frame_ignores_previous_action() -> None:
    model = make_model()
    batch = make_batch(model.cfg, b=2, w=1)
    other = dict(batch, prev_actions=batch["prev_actions"] + 5.0)
    with torch.no_grad():
        z, _ = model(**batch, state=model.initial_state(2))
        z_other, _ = model(**other, state=model.initial_state(2))
    torch.testing.assert_close(z, z_other)


def test_heads_shapes_and_prefix_logits_by_hand() -> None:
    model = make_model()
    cfg = model.cfg
    batch = make_batch(cfg, b=2, w=4)
    with torch.no_grad():
        z, _ = model(**batch, state=model.initial_state(2))
        logits = model.prefix_logits(z, batch["text_tokens"], batch["text_mask"])
        logits_one = model.prefix_logits(z[:, 1], batch["text_tokens"], batch["text_mask"])
        u = model.temporal_embedding(z)
        s_hat = model.expected_position(logits)
        # by hand for row 0 (3 real tokens), frame 2
        q = F.normalize(model.g(z[0, 2].mean(0)), dim=-1)
        wc = model.w_c(batch["text_tokens"][0, :3])
        p = torch.stack([wc[: j + 1].mean(0) for j in range(3)])
        expected = F.normalize(p, dim=-1) @ q / cfg.tau_p
    assert logits.shape == (2, 4, M) and s_hat.shape == (2, 4) and u.shape == (2, 4, cfg.temp_dim)
    torch.testing.assert_close(logits[:, 1], logits_one)
    torch.testing.assert_close(logits[0, 2, :3], expected)
    assert torch.isinf(logits[0, :, 3:]).all() and torch.isfinite(logits[1]).all()
    assert ((s_hat[0] >= 1) & (s_hat[0] <= 3)).all() and ((s_hat[1] >= 1) & (s_hat[1] <= M)).all()
    torch.testing.assert_close(u.norm(dim=-1), torch.ones(2, 4))
    pi = torch.tensor([[0.2, 0.3, 0.5]])
    torch.testing.assert_close(SSDTPE.expected_position(pi.log()), torch.tensor([0.2 + 0.6 + 1.5]))


def _all_losses(model: SSDTPE, b: int = 2, w: int = 4) -> torch.Tensor:
    cfg = model.cfg
    batch = make_batch(cfg, b=b, w=w)
    z, _ = model(**batch, state=model.initial_state(b))
    logits = model.prefix_logits(z, batch["text_tokens"], batch["text_mask"])  # (B, W, M)
    mask = batch["text_mask"][:, None].expand(b, w, M)
    target = torch.softmax(torch.randn(b, w, M), -1).masked_fill(~mask, 0.0)
    target = target / target.sum(-1, keepdim=True)
    valid = torch.ones(b * w, dtype=torch.bool)
    t = torch.arange(w).repeat(b)
    parts = {
        "sem": loss_sem(logits.flatten(0, 1), target.flatten(0, 1), mask.flatten(0, 1), valid),
        "ord": loss_ord(model.expected_position(logits), torch.ones(b, w - 1, dtype=torch.bool)),
        "temp": loss_temp(
            model.temporal_embedding(z).flatten(0, 1),
            torch.arange(b).repeat_interleave(w),
            t,
            t.float() / (w - 1),
            valid,
            cfg.tau_c,
            cfg.delta_neg,
            cfg.delta_r,
        ),
    }
    return ss_dtpe_loss(parts, cfg)


SWITCHES = [
    dict(use_sem=False),
    dict(use_ord=False),
    dict(use_temp=False),
    dict(use_sem=False, use_ord=False),
    dict(use_sem=False, use_temp=False),
    dict(use_ord=False, use_temp=False),
]


@pytest.mark.parametrize("overrides", VARIANTS + SWITCHES, ids=IDS + [str(s) for s in SWITCHES])
def test_forward_backward_gives_finite_grads(overrides: dict[str, object]) -> None:
    model = make_model(**overrides)
    loss = _all_losses(model)
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert model.z_init.grad is not None
    if model.cfg.use_sem or model.cfg.use_ord:
        assert model.w_c.weight.grad is not None and model.w_c.weight.grad.abs().sum() > 0


def test_time_only_reads_time_not_images() -> None:
    model = make_model(inputs="time_only")
    batch = make_batch(model.cfg, b=2, w=3)
    noisy = dict(batch, images=torch.zeros_like(batch["images"]), prev_actions=torch.zeros_like(batch["prev_actions"]))
    later = dict(batch, t_norm=batch["t_norm"] + 0.5)
    with torch.no_grad():
        z, _ = model(**batch, state=model.initial_state(2))
        z_noisy, _ = model(**noisy, state=model.initial_state(2))
        z_later, _ = model(**later, state=model.initial_state(2))
    torch.testing.assert_close(z, z_noisy)
    assert not torch.allclose(z, z_later)
    assert model.short_term is None


def test_none_aggregator_depends_only_on_current_evidence() -> None:
    model = make_model(aggregator="none")
    batch = make_batch(model.cfg, b=2, w=4)
    with torch.no_grad():
        z, _ = model(**batch, state=model.initial_state(2))
        z_last, _ = model(**window(batch, slice(3, 4)), state=model.initial_state(2))
    torch.testing.assert_close(z[:, 3:], z_last)


@pytest.mark.parametrize(
    ("overrides", "pattern"),
    [
        (dict(hidden=30, heads=4), r"30.*4"),
        (dict(image_size=(60, 64), obs_downsample=16), r"60.*16"),
        (dict(mamba_dt_min=0.5, mamba_dt_max=0.1), r"0\.5.*0\.1"),
        (dict(aggregator="gru"), r"gru"),
        (dict(inputs="video"), r"video"),
        (dict(tau_p=0.0), r"tau_p.*0\.0"),
        (dict(progress_tokens=0), r"progress_tokens.*0"),
        (dict(prefix_dim=0), r"prefix_dim.*0"),
    ],
)
def test_config_validation_names_the_values(overrides: dict[str, object], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        SSDTPEConfig(**overrides)  # type: ignore[arg-type]


def test_config_roundtrip_and_defaults() -> None:
    cfg = SSDTPEConfig.cpu_preset(aggregator="lstm", image_size=(32, 48))
    back = SSDTPEConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.image_size == (32, 48)
    paper = SSDTPEConfig()
    assert (paper.hidden, paper.heads, paper.progress_tokens, paper.mamba_state, paper.mamba_conv) == (256, 8, 8, 16, 4)
    assert paper.prefix_width == 256 and paper.lstm_width == 256 and paper.num_obs_tokens == 64
    assert dataclasses.replace(SSDTPEConfig.cpu_preset(), hidden=32).prefix_width == 32
    assert SSDTPEConfig.cpu_preset(prefix_dim=24).prefix_width == 24
    with pytest.raises(ValueError, match="bogus"):
        SSDTPEConfig.from_dict({"bogus": 1})


def test_configs_saved_before_the_ffn_switch_keep_the_residual() -> None:
    """Run configs written before ``ffn_residual`` existed were trained with U + FFN(LN(U))."""
    old = SSDTPEConfig.cpu_preset().to_dict()
    del old["ffn_residual"]
    assert SSDTPEConfig.from_dict(old).ffn_residual is True
    literal = SSDTPEConfig.cpu_preset(ffn_residual=False).to_dict()
    assert SSDTPEConfig.from_dict(literal).ffn_residual is False  # a saved False stays False


@pytest.mark.parametrize("residual", [False, True])
def test_progress_attention_is_the_printed_formula(residual: bool) -> None:
    """Z_t = FFN(LN(U)) (paper, plus the pre-norm), or U + FFN(LN(U)); U = P~ + Attn(LN(P~), E, E)."""
    from prowam_model.progress.ss_dtpe import ProgressAttention

    torch.manual_seed(0)
    block = ProgressAttention(tiny_cfg(ffn_residual=residual))
    p_tilde, evidence = torch.randn(2, 3, 16), torch.randn(2, 5, 16)
    with torch.no_grad():
        u = p_tilde + block.attn(block.ln_q(p_tilde), evidence, evidence, need_weights=False)[0]
        ffn = block.ffn.proj(torch.nn.functional.gelu(block.ffn.fc(block.ln_ffn(u))))
        torch.testing.assert_close(block(p_tilde, evidence), u + ffn if residual else ffn)


def test_model_rejects_wrong_image_size() -> None:
    model = make_model()
    batch = make_batch(model.cfg, b=1, w=1)
    batch["images"] = torch.rand(1, 1, 3, 32, 32)
    with pytest.raises(ValueError, match=r"16, 16"):
        model(**batch, state=model.initial_state(1))


def test_state_is_a_progress_state() -> None:
    model = make_model(aggregator="transformer")
    state = model.initial_state(2)
    assert isinstance(state, ProgressState) and state.buf is not None and state.buf_len is not None
    assert state.buf.shape == (2, 3, 3, 16) and state.buf_len.tolist() == [0, 0]
