"""The small-backbone WAM: sampling with the context's keys and values cached equals sampling without."""

from __future__ import annotations

import pytest
import torch
from wam_helpers import random_batch, random_wam


@pytest.mark.parametrize(
    "variant,path",
    [("prowam", "action_future"), ("prowam", "action_visual"), ("prowam", "all_future"), ("joint", "action_future"),
     ("action_only", "action_future"), ("no_hpim", "action_future")],
)  # fmt: skip
def test_kv_cached_sampling_equals_uncached(variant: str, path: str) -> None:
    model = random_wam(variant, path=path).eval()
    batch = random_batch()
    with torch.inference_mode():
        a1, v1, d1 = model.sample(batch, torch.Generator().manual_seed(7), kv_cache=True)
        a2, v2, d2 = model.sample(batch, torch.Generator().manual_seed(7), kv_cache=False)
        a3, _, _ = model.sample(batch, torch.Generator().manual_seed(8), kv_cache=True)
    torch.testing.assert_close(a1, a2, rtol=0, atol=1e-5)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-5)
    torch.testing.assert_close(d1, d2)
    assert (a1 - a3).abs().max() > 1e-3  # other noise, another chunk: the comparison can fail


def test_the_cache_records_omega_as_the_uncached_pass() -> None:
    model = random_wam().eval()
    batch = random_batch()
    rec_cached: dict[str, list[torch.Tensor]] = {}
    rec_plain: dict[str, list[torch.Tensor]] = {}
    with torch.inference_mode():
        model.sample(batch, torch.Generator().manual_seed(1), record=rec_cached, kv_cache=True)
        model.sample(batch, torch.Generator().manual_seed(1), record=rec_plain, kv_cache=False)
    assert len(rec_cached["omega"]) == len(rec_plain["omega"]) == model.cfg.layers * model.cfg.flow.infer_steps
    for a, b in zip(rec_cached["omega"], rec_plain["omega"], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def _velocities(model, batch, z, z_prev, record=None):  # noqa: ANN001, ANN202
    cur = model.latents.encode(batch.image[:, None])[:, 0]
    layout = model.layout(batch.text.shape[1])
    allowed = model.allowed(layout, batch.text_mask)
    d, _ = model.gate(batch, cur, z, z_prev)
    context = model.context_tokens(batch, cur, z)
    g = torch.Generator().manual_seed(5)
    x_v = torch.randn(batch.image.shape[0], layout.future, model.latents.channels, generator=g)
    x_a = torch.randn(batch.image.shape[0], model.cfg.action_horizon, model.action_dim, generator=g)
    s = torch.full((batch.image.shape[0],), 0.6)
    v_vid, v_act, _ = model.velocities(context, x_v, x_a, s, s, layout, allowed, z, d, record=record)
    return v_vid, v_act, layout, d


def test_paper_routing_progress_enters_through_hpim_alone() -> None:
    """progress_routing = "hpim" with d_t = 1 and a uniform relevance: the actions do not depend on Z_t at
    all (no progress token in the context), and HPIM's bias is the layer's log(eta_l + eps)."""
    model = random_wam("prowam", gate="one", relevance="uniform").eval()
    assert model.cfg.progress_routing == "hpim" and model.progress_in is None
    batch = random_batch()
    record: dict[str, list[torch.Tensor]] = {}
    with torch.inference_mode():
        v1, a1, layout, d = _velocities(model, batch, batch.z, batch.z_prev, record)
        other = torch.randn_like(batch.z)
        v2, a2, layout2, _ = _velocities(model, batch, other, torch.randn_like(batch.z))
    assert layout.context == layout2.context == batch.text.shape[1] + 1 + model.tokens_per_frame  # text, state, O_t
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    torch.testing.assert_close(v1, v2, rtol=0, atol=0)
    assert (d == 1).all() and all((omega == 1).all() for omega in record["omega"])
    for layer in range(model.cfg.layers):
        beta = model.hpim.beta(layer, record["omega"][layer], d)
        torch.testing.assert_close(beta, model.hpim.eta[layer].expand_as(beta).to(beta.dtype))


@pytest.mark.parametrize("variant", ["action_only", "joint"])
def test_action_only_and_joint_take_no_progress(variant: str) -> None:
    """The paper's action-only WAM and the plain joint WAM: no progress token, no HPIM, Z_t ignored."""
    model = random_wam(variant).eval()
    assert model.progress_in is None and model.hpim is None
    batch = random_batch()
    with torch.inference_mode():
        _, a1, layout, _ = _velocities(model, batch, batch.z, batch.z_prev)
        _, a2, _, _ = _velocities(model, batch, torch.randn_like(batch.z), torch.randn_like(batch.z))
    assert layout.context == batch.text.shape[1] + 1 + model.tokens_per_frame
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)


def test_no_hpim_and_hpim_plus_context_put_progress_in_the_context() -> None:
    batch = random_batch()
    for model in (random_wam("no_hpim"), random_wam("prowam", progress_routing_context=True)):
        model.eval()
        with torch.inference_mode():
            _, a1, layout, _ = _velocities(model, batch, batch.z, batch.z_prev)
            _, a2, _, _ = _velocities(model, batch, torch.randn_like(batch.z), batch.z_prev)
        assert layout.context == batch.text.shape[1] + 1 + model.progress_tokens + model.tokens_per_frame
        assert (a1 - a2).abs().max() > 1e-4


def test_an_action_prefix_starts_the_chunk_exactly_and_conditions_the_rest() -> None:
    wam, batch = random_wam().eval(), random_batch()
    free, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0))
    prefix = torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(1))  # (B, L, A)
    fixed, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0), action_prefix=prefix)
    torch.testing.assert_close(fixed[:, :2], prefix, rtol=0, atol=0)
    assert not torch.allclose(fixed[:, 2:], free[:, 2:], atol=1e-4)  # the rest continues the prefix
    again, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0), action_prefix=prefix)
    torch.testing.assert_close(again, fixed, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"action_prefix must be \(B=3, L, A=3\), got \(3, 2, 5\)"):
        wam.sample(batch, action_prefix=torch.zeros(3, 2, 5))
    with pytest.raises(ValueError, match=r"action_prefix length 6 must be in \[1, H_a = 6\)"):
        wam.sample(batch, action_prefix=torch.zeros(3, 6, 3))


def test_a_cached_network_evaluation_needs_the_step_modulations() -> None:
    model = random_wam().eval()
    batch = random_batch()
    with torch.inference_mode():
        z, d, layout, allowed, context, _ = model.sampling_context(batch)
        cache = model.context_cache(context, layout, allowed, z)
        b = batch.image.shape[0]
        x_v = torch.randn(b, layout.future, model.latents.channels)
        x_a = torch.randn(b, model.cfg.action_horizon, model.action_dim)
        s = torch.full((b,), 0.6)
        with pytest.raises(ValueError, match="needs mods"):
            model.velocities(context, x_v, x_a, s, s, layout, allowed, z, d, cache=cache)
        mods = model.mot.step_modulations(s[:1], s[:1])[0]
        cached = model.velocities(context, x_v, x_a, s, s, layout, allowed, z, d, cache=cache, mods=mods)
        plain = model.velocities(context, x_v, x_a, s, s, layout, allowed, z, d)
    torch.testing.assert_close(cached[0], plain[0], rtol=0, atol=1e-5)
    torch.testing.assert_close(cached[1], plain[1], rtol=0, atol=1e-5)
