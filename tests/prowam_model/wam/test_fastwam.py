"""The WAM + HPIM on the Fast-WAM backbone (``FastJointWAM``): the ablation switches of the small
backbone (progress sources, modulation paths) reach it."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from wam_helpers import random_batch

from prowam_model.wam.fastwam import FastJointWAM
from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig, Modulation
from prowam_model.wam.hpim import HPIMConfig
from prowam_model.wam.joint_wam import StatelessProgress, TimeProgress, WAMBatch, WAMConfig

pytestmark = pytest.mark.filterwarnings("ignore:CUDA is not available:UserWarning")


def fast_wam(**overrides: object) -> FastJointWAM:
    hpim = overrides.pop("hpim", {})
    cfg = WAMConfig(dim=16, heads=2, layers=3, action_horizon=4, future_frames=1, frame_stride=4,
                    image_size=(32, 32), latent="pooled_pixels", latent_resolution=8, latent_patch=4,
                    hpim=HPIMConfig(dim=8, heads=2, **hpim), **overrides)  # fmt: skip
    torch.manual_seed(4)
    fastwam = FastWAMBackboneConfig.tiny(num_layers=3, num_inference_steps=2)
    return FastJointWAM(cfg, fastwam, action_dim=3, state_dim=5, text_dim=10, progress_dim=12, progress_tokens=4)


def fast_batch() -> WAMBatch:
    """random_batch with the 4 pixel frames per future latent frame that the Wan-style VAE takes, H_a = 4."""
    batch = random_batch()
    g = torch.Generator().manual_seed(5)
    return dataclasses.replace(
        batch,
        future_images=torch.rand(3, 4, 3, 32, 32, generator=g),
        future_valid=torch.tensor([[True] * 4, [True, True, False, False], [True] * 4]),
        actions=batch.actions[:, :4],
        action_valid=batch.action_valid[:, :4],
    )


def loss(wam: FastJointWAM, batch: WAMBatch) -> torch.Tensor:
    torch.manual_seed(0)  # the backbone draws its training noise from torch's global RNG (LeRobot's code)
    return wam(batch).loss


@pytest.mark.parametrize(("source", "module"), [("stateless", StatelessProgress), ("time_only", TimeProgress)])
def test_stand_in_progress_sources_replace_ss_dtpe(source: str, module: type) -> None:
    wam = fast_wam(progress_source=source, progress_routing="hpim+context")
    stand_in = wam.stateless if source == "stateless" else wam.time_progress
    assert isinstance(stand_in, module)
    batch = fast_batch()
    out = loss(wam, batch)
    out.backward()
    assert torch.isfinite(out)
    assert sum(float(p.grad.abs().sum()) for p in stand_in.parameters() if p.grad is not None) > 0
    other_z = dataclasses.replace(batch, z=torch.randn_like(batch.z), z_prev=torch.randn_like(batch.z_prev))
    with torch.no_grad():
        assert torch.equal(loss(wam, other_z), loss(wam, batch))  # SS-DTPE's tokens are not read
        # what the stand-in reads does reach the loss
        moved = (dataclasses.replace(batch, t_norm=batch.t_norm + 0.5) if source == "time_only"
                 else dataclasses.replace(batch, prev_action=batch.prev_action + 1.0))  # fmt: skip
        assert not torch.allclose(loss(wam, moved), loss(wam, batch))
    actions, latents, d = wam.sample(batch, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (3, 4, 3) and torch.isfinite(actions).all() and d.shape == (3,)


def test_ss_dtpe_source_reads_the_batch_tokens() -> None:
    wam = fast_wam()  # the paper's: prowam, ss_dtpe, routing hpim
    assert wam.stateless is None and wam.time_progress is None
    batch = fast_batch()
    with torch.no_grad():
        other_z = dataclasses.replace(batch, z=torch.randn_like(batch.z), z_prev=torch.randn_like(batch.z_prev))
        assert not torch.allclose(loss(wam, other_z), loss(wam, batch))


@pytest.mark.parametrize("path", ["action_future", "all_future", "action_visual"])
def test_every_modulation_path_trains_and_samples(path: str) -> None:
    wam = fast_wam(hpim={"path": path})
    batch = fast_batch()
    d = torch.full((3,), 0.5)
    mod = wam.future_bias(batch.z, d)
    assert isinstance(mod, Modulation) and mod.path == path
    assert (mod.current is not None) == (path == "action_visual")
    if mod.current is not None:  # log(eta_l + eps) of each layer
        for layer in range(3):
            expected = torch.log(wam.hpim.eta[layer] + wam.hpim.cfg.eps).expand(3)
            torch.testing.assert_close(mod.current(layer), expected)
    out = loss(wam, batch)
    out.backward()
    assert torch.isfinite(out)
    actions, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (3, 4, 3) and torch.isfinite(actions).all()


def test_paths_differ_once_the_bias_is_not_zero() -> None:
    """The same weights under two paths give different losses: the switch reaches the attention."""
    batch = fast_batch()
    losses = {}
    for path in ("action_future", "all_future", "action_visual"):
        wam = fast_wam(hpim={"path": path, "gate": "one", "psi": 0.5})
        assert (wam.hpim.eta - 1.0).abs().min() > 0.1  # log(eta_l + eps) is far from zero on every layer
        with torch.no_grad():
            losses[path] = float(loss(wam, batch))
    assert len({round(v, 7) for v in losses.values()}) == 3, losses
