"""Contract tests for the Fast-WAM backbone: LeRobot equivalence, where the bias acts, the ProWAM
training step and inference chunk, weight folders."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from lerobot.policies.fastwam.wan.modular import ActionDiT, FastWAM, MoT
from lerobot.policies.fastwam.wan.video_dit import WanVideoDiT
from safetensors.torch import save_file

from prowam_model.wam.fastwam_backbone import (
    FastWAMBackbone,
    FastWAMBackboneConfig,
    Modulation,
    PooledPixelVAE,
    WeightsNotFoundError,
    build_fastwam_backbone,
    tiny_fastwam_backbone,
)

pytestmark = pytest.mark.filterwarnings("ignore:CUDA is not available:UserWarning")

B, H_A, A, TEXT, L_TEXT = 2, 8, 7, 16, 5


def mot_inputs(model: FastWAMBackbone, seed: int = 0) -> tuple[dict, int, int, int]:
    """LeRobot's pre_dit states of random latents/actions: (MoT kwargs, video len, action len, tokens/frame)."""
    g = torch.Generator().manual_seed(seed)
    latents = torch.randn(B, PooledPixelVAE.z_dim, 3, 4, 4, generator=g)  # 1 current + 2 future latent frames
    actions = torch.randn(B, H_A, A, generator=g)
    context = torch.randn(B, L_TEXT, TEXT, generator=g)
    mask = torch.ones(B, L_TEXT, dtype=torch.bool)
    video = model.video_expert.pre_dit(
        x=latents,
        timestep=torch.tensor([300.0, 700.0]),
        context=context,
        context_mask=mask,
        fuse_vae_embedding_in_latents=True,
    )
    action = model.action_expert.pre_dit(
        action_tokens=actions, timestep=torch.tensor([500.0, 100.0]), context=context, context_mask=mask
    )
    kwargs = {
        "embeds_all": {"video": video["tokens"], "action": action["tokens"]},
        "freqs_all": {"video": video["freqs"], "action": action["freqs"]},
        "context_all": {
            "video": {"context": video["context"], "mask": video["context_mask"]},
            "action": {"context": action["context"], "mask": action["context_mask"]},
        },
        "t_mod_all": {"video": video["t_mod"], "action": action["t_mod"]},
    }
    return kwargs, video["tokens"].shape[1], action["tokens"].shape[1], int(video["meta"]["tokens_per_frame"])


def masks(model: FastWAMBackbone, nv: int, na: int, tpf: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(joint mask, LeRobot's own mask = action-only variant), both boolean (L, L)."""
    joint = model._build_mot_attention_mask(nv, na, tpf, torch.device("cpu"))
    lerobot = FastWAM._build_mot_attention_mask(model, nv, na, tpf, torch.device("cpu"))
    return joint, lerobot


def sample(seed: int = 0, progress_dim: int | None = None) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {
        "video": torch.rand(B, 3, 9, 64, 64, generator=g),  # [0, 1] pixels, 9 frames
        "action": torch.randn(B, H_A, A, generator=g),
        "context": torch.randn(B, L_TEXT, TEXT, generator=g),
        "context_mask": torch.ones(B, L_TEXT, dtype=torch.bool),
    }
    if progress_dim is not None:
        out["progress"] = torch.randn(B, 3, progress_dim, generator=g)  # Z_t, P = 3
    return out


def zeros_bias(layer: int, h: torch.Tensor) -> torch.Tensor:
    return h.new_zeros(h.shape[:2])


def test_zero_bias_joint_mask_equals_lerobot_mot() -> None:
    cfg = FastWAMBackboneConfig.tiny()
    torch.manual_seed(0)
    experts = {"video": WanVideoDiT(**cfg.video_dit_config()), "action": ActionDiT(**cfg.action_dit_config())}
    reference = MoT(experts, mot_checkpoint_mixed_attn=False)  # LeRobot's own MoT
    model = tiny_fastwam_backbone()
    model.mot.load_state_dict(reference.state_dict())  # strict: our layers keep LeRobot's keys
    kwargs, nv, na, tpf = mot_inputs(model)
    joint, lerobot_mask = masks(model, nv, na, tpf)
    assert joint[nv:, tpf:nv].all() and not lerobot_mask[nv:, tpf:nv].any()  # action -> future opened
    assert not joint[:nv, nv:].any() and not joint[:tpf, tpf:nv].any()  # video never sees actions; causal

    with torch.no_grad():
        ref = reference(attention_mask=joint, **kwargs)
        ours = model.mot(attention_mask=joint, future_bias=zeros_bias, **kwargs)
        ref_action_only = reference(attention_mask=lerobot_mask, **kwargs)
    diff = max((ours[k] - ref[k]).abs().max().item() for k in ("video", "action"))
    assert diff < 1e-5, diff
    # the comparison is sensitive: the joint mask changes the action outputs
    assert (ref["action"] - ref_action_only["action"]).abs().max() > 1e-3


def test_bias_changes_only_action_tokens_and_is_called_per_layer() -> None:
    model = tiny_fastwam_backbone(num_layers=3)
    kwargs, nv, na, tpf = mot_inputs(model)
    joint, _ = masks(model, nv, na, tpf)
    seen: list[tuple[int, torch.Tensor]] = []
    g = torch.Generator().manual_seed(1)
    bias = 2.0 * torch.randn(B, nv - tpf, generator=g)

    def random_bias(layer: int, h: torch.Tensor) -> torch.Tensor:
        seen.append((layer, h))
        return bias

    with torch.no_grad():
        base = model.mot(attention_mask=joint, future_bias=zeros_bias, **kwargs)
        biased = model.mot(attention_mask=joint, future_bias=random_bias, **kwargs)
    assert [layer for layer, _ in seen] == [0, 1, 2]
    assert seen[0][1].shape == (B, nv - tpf, model.video_expert.hidden_dim)  # (B, F, D_video), F = 2 frames x 4
    assert torch.equal(seen[0][1], kwargs["embeds_all"]["video"][:, tpf:])  # layer 0 input = embedded futures
    assert not torch.allclose(seen[1][1], seen[0][1])  # later layers get their own input states
    assert torch.allclose(biased["video"], base["video"], atol=1e-6)
    assert (biased["action"] - base["action"]).abs().max() > 1e-3


def test_very_negative_bias_closes_action_to_future() -> None:
    model = tiny_fastwam_backbone()
    kwargs, nv, na, tpf = mot_inputs(model)
    joint, action_only = masks(model, nv, na, tpf)
    with torch.no_grad():
        closed = model.mot(attention_mask=joint, future_bias=lambda _layer, h: h.new_full(h.shape[:2], -1e9), **kwargs)
        reference = model.mot(attention_mask=action_only, **kwargs)  # LeRobot's path, boolean mask
    assert (closed["action"] - reference["action"]).abs().max() < 1e-5


def test_tiny_training_step_gives_finite_losses_and_gradients() -> None:
    torch.manual_seed(0)
    model = tiny_fastwam_backbone(progress_dim=6)
    log_scale = torch.zeros((), requires_grad=True)  # stands in for HPIM's parameters

    out = model.losses(sample(progress_dim=6), future_bias=lambda _layer, h: log_scale + h.new_zeros(h.shape[:2]))
    assert set(out) == {"loss", "loss_act", "loss_vid"}
    assert all(torch.isfinite(v) for v in out.values())
    assert out["loss"].item() == pytest.approx(out["loss_act"].item() + out["loss_vid"].item(), rel=1e-6)
    out["loss"].backward()
    action_params = [p for n, p in model.mot.named_parameters() if ".action." in n]
    assert action_params and all(p.grad is not None for p in action_params)
    assert sum(float(p.grad.abs().sum()) for p in action_params) > 0
    assert float(model.progress_encoder.weight.grad.abs().sum()) > 0  # SS-DTPE tokens reach the loss
    assert log_scale.grad is not None and log_scale.grad != 0  # the bias is inside the graph
    loss, metrics = model.training_loss(sample(progress_dim=6))  # LeRobot's contract still holds
    assert torch.isfinite(loss) and set(metrics) == {"loss_video", "loss_action"}


def test_inference_chunk_shape_seed_and_bias() -> None:
    model = tiny_fastwam_backbone()
    s = sample()
    calls: list[int] = []

    def counting(layer: int, h: torch.Tensor) -> torch.Tensor:
        calls.append(layer)
        return h.new_zeros(h.shape[:2])

    args = (s["video"][:, :, 0], s["context"], s["context_mask"])
    out = model.infer_chunk(
        *args, action_horizon=H_A, num_video_frames=9, future_bias=counting, num_inference_steps=3, seed=0
    )
    assert out["action"].shape == (B, H_A, A) and torch.isfinite(out["action"]).all()
    assert out["video_latents"].shape == (B, PooledPixelVAE.z_dim, 3, 4, 4)
    assert calls == [0, 1] * 3  # every layer of every Euler step
    again = model.infer_chunk(*args, action_horizon=H_A, num_video_frames=9, num_inference_steps=3, seed=0)
    assert torch.allclose(again["action"], out["action"], atol=1e-6)  # zero bias == no bias, same seed
    closed = model.infer_chunk(
        *args,
        action_horizon=H_A,
        num_video_frames=9,
        num_inference_steps=3,
        seed=0,
        future_bias=lambda _layer, h: h.new_full(h.shape[:2], -1e9),
    )
    assert not torch.allclose(closed["action"], out["action"], atol=1e-4)


def _tanh_bias(layer: int, h: torch.Tensor) -> torch.Tensor:
    return torch.tanh(h.float().mean(-1)) * (layer + 1)  # depends on the future states at each layer


@pytest.mark.parametrize(
    "bias",
    [
        None,
        _tanh_bias,
        Modulation(_tanh_bias, "all_future"),
        Modulation(_tanh_bias, "action_visual", lambda layer: torch.full((B,), -0.5 - layer)),
    ],
    ids=["no-bias", "action_future", "all_future", "action_visual"],
)
def test_kv_cached_chunk_equals_uncached(bias: object, monkeypatch: pytest.MonkeyPatch) -> None:
    model = tiny_fastwam_backbone(progress_dim=6)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # Wan zero-initialises its head: give the future latents a non-zero velocity
        for p in model.parameters():
            if not p.abs().any():
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
    s = sample(progress_dim=6)
    args = (s["video"][:, :, 0], s["context"], s["context_mask"])
    kw = {"action_horizon": H_A, "num_video_frames": 9, "num_inference_steps": 4, "seed": 0,
          "progress": s["progress"], "future_bias": bias}  # fmt: skip
    plain = model.infer_chunk(*args, **kw, kv_cache=False)
    prefills: list[int] = []
    prefill = model.mot.prefill_current
    monkeypatch.setattr(model.mot, "prefill_current", lambda *a: prefills.append(1) or prefill(*a))
    cached = model.infer_chunk(*args, **kw, kv_cache=True)
    assert prefills == [1]  # the current frame and the context keys once per chunk, not per step
    torch.testing.assert_close(cached["action"], plain["action"], rtol=0, atol=1e-5)
    torch.testing.assert_close(cached["video_latents"], plain["video_latents"], rtol=0, atol=1e-5)
    one_step = model.infer_chunk(*args, **{**kw, "num_inference_steps": 1}, kv_cache=False)
    assert (plain["video_latents"] - one_step["video_latents"]).abs().max() > 1e-2  # the test is not vacuous
    assert (plain["action"] - one_step["action"]).abs().max() > 1e-2


def test_kv_cache_refuses_a_current_frame_that_sees_more() -> None:
    model = tiny_fastwam_backbone()
    kwargs, nv, na, tpf = mot_inputs(model)
    video = {"tokens": kwargs["embeds_all"]["video"], "freqs": kwargs["freqs_all"]["video"]}
    mask = torch.ones(nv + na, nv + na, dtype=torch.bool)  # a bidirectional video mask
    with pytest.raises(ValueError, match="current frame's tokens to see only themselves"):
        model.mot.prefill_current(video, {}, mask)


def test_missing_pretrained_paths_are_named(tmp_path: Path) -> None:
    base = tmp_path / "fastwam_base"
    with pytest.raises(WeightsNotFoundError, match=re.escape(str(base / "model.safetensors"))):
        tiny_fastwam_backbone(fastwam_base_path=str(base))
    wan = tmp_path / "Wan2.2-TI2V-5B-Diffusers"
    (wan / "vae").mkdir(parents=True)
    (wan / "vae" / "config.json").write_text("{}")
    cfg = FastWAMBackboneConfig.tiny(wan22_path=str(wan), umt5_path=str(tmp_path / "umt5-xxl"), load_text_encoder=True)
    with pytest.raises(WeightsNotFoundError) as err:
        build_fastwam_backbone(cfg)
    message = str(err.value)
    assert "\n" not in message
    assert str(wan / "text_encoder" / "config.json") in message and str(tmp_path / "umt5-xxl") in message
    assert str(wan / "vae") not in message  # only what is missing


def test_fastwam_base_checkpoint_loads_and_reinitialises_action_layers(tmp_path: Path) -> None:
    torch.manual_seed(0)
    source = tiny_fastwam_backbone()
    save_file({f"model.{k}": v.contiguous() for k, v in source.state_dict().items()}, tmp_path / "model.safetensors")
    loaded = tiny_fastwam_backbone(fastwam_base_path=str(tmp_path))
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in source.state_dict().items())
    other = tiny_fastwam_backbone(fastwam_base_path=str(tmp_path), action_dim=5)  # another embodiment
    w = "mot.layers.0.blocks.video.self_attn.q.weight"
    assert torch.equal(other.state_dict()[w], source.state_dict()[w])
    assert other.action_expert.head.weight.shape == (5, source.action_expert.hidden_dim)
    with pytest.raises(ValueError, match="has shape"):
        tiny_fastwam_backbone(fastwam_base_path=str(tmp_path), video_ffn_dim=32)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"action_horizon": 10}, r"action_horizon \(10\) must be a multiple of num_video_frames - 1 \(8\)"),
        ({"num_video_frames": 8}, "1 \\+ 4k"),
        ({"image_size": (48, 64)}, r"\(48, 64\) must be a multiple of \(32, 32\)"),
        ({"variant": "both"}, "variant must be one of"),
        ({"vae": "wan22"}, "needs fastwam.wan22_path"),
    ],
)
def test_config_rejects_bad_values(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FastWAMBackboneConfig.tiny(**overrides)


def test_with_hpim_bias() -> None:
    hpim_mod = pytest.importorskip("prowam_model.wam.hpim")
    torch.manual_seed(0)
    p, d_p = 3, 6
    model = tiny_fastwam_backbone(num_layers=3, progress_dim=d_p)
    hpim = hpim_mod.HPIM(
        hpim_mod.HPIMConfig(dim=16, heads=2),
        num_layers=3,
        video_dim=model.video_expert.hidden_dim,
        obs_dim=PooledPixelVAE.z_dim,
        text_dim=TEXT,
        progress_dim=d_p,
    )
    s = sample(progress_dim=d_p)
    z, z_prev = s["progress"], torch.randn(B, p, d_p)
    current = model.encode_frames(s["video"][:, :, :1])  # (B, z, 1, 4, 4)
    obs_tokens = current.flatten(2).transpose(1, 2)  # (B, 16, z): current-frame tokens for phi_o
    d = hpim.global_gate(obs_tokens, s["context"], s["context_mask"], z, z_prev)  # (B,)
    out = model.losses(s, future_bias=lambda layer, h: hpim.log_beta(layer, h, z, d))
    out["loss"].backward()
    assert torch.isfinite(out["loss"])
    for name, module in (("relevance", hpim.relevance[1]), ("gate", hpim.gate_net)):
        grads = [q.grad for q in module.parameters() if q.grad is not None]
        assert grads and sum(float(g.abs().sum()) for g in grads) > 0, name


def _mot_with_mask(model: FastWAMBackbone, mask: torch.Tensor, kwargs: dict) -> dict[str, torch.Tensor]:
    """LeRobot's own MoT (boolean mask, no bias) on ``model``'s weights."""
    return MoT.forward(model.mot, attention_mask=mask, **kwargs)


def test_all_future_path_biases_the_future_rows_too() -> None:
    model = tiny_fastwam_backbone(num_layers=3)
    kwargs, nv, na, tpf = mot_inputs(model)
    joint, action_only = masks(model, nv, na, tpf)
    bias = 2.0 * torch.randn(B, nv - tpf, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        base = model.mot(attention_mask=joint, future_bias=zeros_bias, **kwargs)
        biased = model.mot(attention_mask=joint, future_bias=Modulation(lambda _l, _h: bias, "all_future"), **kwargs)
        closed = model.mot(
            attention_mask=joint, future_bias=Modulation(lambda _l, h: h.new_full(h.shape[:2], -1e9), "all_future"),
            **kwargs,
        )  # fmt: skip
        # reference: neither the action rows nor the future video rows may see the future keys
        no_future = action_only.clone()
        no_future[tpf:nv, tpf:nv] = False
        reference = _mot_with_mask(model, no_future, kwargs)
    assert (biased["video"][:, tpf:] - base["video"][:, tpf:]).abs().max() > 1e-3  # unlike action_future
    assert torch.allclose(biased["video"][:, :tpf], base["video"][:, :tpf], atol=1e-6)  # current rows: masked
    for key in ("video", "action"):
        assert (closed[key] - reference[key]).abs().max() < 1e-5, key


def test_action_visual_path_scales_the_current_frame_keys() -> None:
    model = tiny_fastwam_backbone(num_layers=3)
    kwargs, nv, na, tpf = mot_inputs(model)
    joint, action_only = masks(model, nv, na, tpf)
    bias = 2.0 * torch.randn(B, nv - tpf, generator=torch.Generator().manual_seed(1))
    seen: list[int] = []

    def zero_eta(layer: int) -> torch.Tensor:
        seen.append(layer)
        return torch.zeros(B)

    with torch.no_grad():
        future_only = model.mot(attention_mask=joint, future_bias=lambda _l, _h: bias, **kwargs)
        zero = model.mot(attention_mask=joint, future_bias=Modulation(lambda _l, _h: bias, "action_visual", zero_eta),
                         **kwargs)  # fmt: skip
        closed = model.mot(
            attention_mask=joint,
            future_bias=Modulation(lambda _l, h: h.new_full(h.shape[:2], -1e9), "action_visual",
                                   lambda _l: torch.full((B,), -1e9)),
            **kwargs,
        )  # fmt: skip
        actions_only = action_only.clone()
        actions_only[nv:, :tpf] = False  # the action rows see the actions alone
        reference = _mot_with_mask(model, actions_only, kwargs)
    assert seen == [0, 1, 2]
    for key in ("video", "action"):  # log(eta) = 0 on the current keys: the action_future path exactly
        assert torch.allclose(zero[key], future_only[key], atol=1e-6), key
    assert (closed["action"] - reference["action"]).abs().max() < 1e-5
    assert torch.allclose(closed["video"], future_only["video"], atol=1e-6)  # the video rows are untouched


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"path": "everything"}, r"Modulation.path must be one of .*'everything'"),
        ({"path": "action_visual"}, r"needed with path 'action_visual' and only then.*current None"),
        ({"path": "all_future", "current": lambda _l: torch.zeros(B)}, r"path 'all_future' and current set"),
    ],
)
def test_modulation_rejects_bad_paths(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Modulation(zeros_bias, **kwargs)
