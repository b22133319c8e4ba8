"""Interaction anchors: the camera projection, the targets, the heat-map loss, the head and its place in the WAM."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from wam_helpers import TINY_W, random_batch, sample_camera, seeded_wam

from prowam_env.world import make_camera
from prowam_model.episodes import DataError
from prowam_model.wam.anchors import (
    AnchorHead,
    CameraConfig,
    anchor_features,
    anchor_loss,
    anchor_statistics,
    anchor_targets,
    backproject,
    gripper_phases,
    pixel_grid,
)
from prowam_model.wam.eval import evaluate_wam
from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.train import WAMTrainConfig, load_wam_config, train_wam

REPO = Path(__file__).resolve().parents[3]


def test_projection_matches_the_generators_camera() -> None:
    cam, config = make_camera(), sample_camera()
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(0.35, 0.6, 20), rng.uniform(-0.25, 0.25, 20), rng.uniform(0.0, 0.3, 20)])
    px, _ = cam.project(points)  # pixels, centre of pixel i at i
    uv, inside = config.project(points)
    np.testing.assert_allclose(uv, (2.0 * px + 1.0) / cam.width - 1.0, atol=1e-5)
    assert inside.all()
    behind = config.project(cam.oMc.translation - cam.oMc.rotation[:, 2])[1]  # 1 m behind the camera
    assert not behind.any()


def test_the_sample_config_holds_the_generators_camera() -> None:
    cfg, _ = load_wam_config(REPO / "configs" / "wam_anchors.toml")
    assert cfg.anchors == 2 and cfg.camera is not None
    np.testing.assert_allclose(cfg.camera.T_world_camera, sample_camera().T_world_camera, atol=1e-5)
    assert WAMConfig.from_dict(cfg.to_dict()) == cfg  # the run's config.json round-trips the calibration


def test_the_multi_step_config_is_the_sample_recipe_with_four_anchors() -> None:
    sample, sample_train = load_wam_config(REPO / "configs" / "wam_anchors.toml")
    multi, multi_train = load_wam_config(REPO / "configs" / "wam_multi_step.toml")
    assert multi.anchors == 4 and multi_train == sample_train
    assert dataclasses.replace(multi, anchors=sample.anchors) == sample


def test_two_legs_give_four_anchors_and_five_phases() -> None:
    """A round trip's gripper: close, open, close, open. Four anchors, each ahead of its frames; the phase
    counts the crossings (0 before the first grasp, 4 after the last release)."""
    camera = sample_camera()
    t = np.arange(60)
    ee = np.column_stack([0.4 + 0.002 * t, 0.004 * t - 0.1, np.full(60, 0.05)])
    command = np.full(60, 0.08)
    command[10:25] = command[40:52] = 0.0  # closed over the two carries
    flag = np.zeros(60)
    flag[[10, 11, 25, 26, 40, 52]] = 1  # the gate labels' anchor frames: grasp 10, release 25, grasp 40, release 52
    uv, valid, where = anchor_targets(ee, flag, camera, anchors=4)
    np.testing.assert_allclose(where, ee[[10, 25, 40, 52]], atol=1e-6)
    for k, t_k in enumerate([10, 25, 40, 52]):
        assert valid[: t_k + 1, k].all() and not valid[t_k + 1 :, k].any()
        np.testing.assert_allclose(uv[0, k], camera.project(ee[t_k])[0][0])
    phases = gripper_phases(command, 0.04)  # a_t executed at t, seen from t + 1
    assert phases.tolist() == [0] * 11 + [1] * 15 + [2] * 15 + [3] * 12 + [4] * 7
    delayed = gripper_phases(command, 0.04, delay=3)
    assert delayed.tolist() == [0] * 14 + [1] * 15 + [2] * 15 + [3] * 12 + [4] * 4


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"fx": 0.0}, "fx"),
        ({"T_world_camera": [[1.0, 0.0, 0.0]]}, "4 x 4"),
        ({"T_world_camera": (2.0 * np.eye(4)).tolist()}, "orthonormal"),
    ],
)
def test_a_bad_calibration_is_refused(fields: dict[str, object], match: str) -> None:
    good = {"width": 64, "height": 64, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 31.5}
    good["T_world_camera"] = np.eye(4).tolist()
    with pytest.raises(ValueError, match=match):
        CameraConfig(**{**good, **fields})


def test_backprojection_inverts_the_projection_on_the_anchor_plane() -> None:
    camera = sample_camera()
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(0.35, 0.6, 12), rng.uniform(-0.25, 0.25, 12), np.full(12, 0.025)])
    uv = torch.from_numpy(camera.project(points)[0]).double().reshape(4, 3, 2)
    back = backproject(uv, camera, torch.full((3,), 0.025, dtype=torch.float64))
    np.testing.assert_allclose(back.reshape(-1, 3).numpy(), points, atol=1e-6)


def test_anchor_statistics_skip_missing_anchors() -> None:
    p = np.array([[[0.4, 0.0, 0.02], [0.5, 0.1, 0.04]], [[0.6, -0.2, 0.03], [np.nan] * 3]])
    height, mean, std = anchor_statistics(p, 2)
    np.testing.assert_allclose(height, [0.025, 0.04], atol=1e-7)
    np.testing.assert_allclose(mean, [0.5, -0.1 / 3, 0.03], atol=1e-6)
    assert (std > 0).all()
    with pytest.raises(ValueError, match="no training episode has a gripper anchor"):
        anchor_statistics(np.full((2, 2, 3), np.nan), 2)


def test_pixel_centres_are_resolution_independent() -> None:
    g64 = pixel_grid(64, 64, torch.device("cpu"), torch.float64).reshape(64, 64, 2)
    g128 = pixel_grid(128, 128, torch.device("cpu"), torch.float64).reshape(128, 128, 2)
    # a 64-px pixel covers 2 x 2 pixels at 128: its centre is the mean of theirs
    torch.testing.assert_close(g64[5, 9], g128[10:12, 18:20].reshape(-1, 2).mean(0))
    assert g64[0, 0].tolist() == [-1 + 1 / 64, -1 + 1 / 64]


def test_targets_are_the_anchors_ahead_of_each_frame() -> None:
    camera = sample_camera()
    t = np.arange(30)
    ee = np.column_stack([0.4 + 0.005 * t, 0.01 * t - 0.1, np.full(30, 0.1)])
    flag = np.zeros(30)
    flag[[10, 11, 12, 22, 23]] = 1  # grasp anchor at 10, release at 22
    uv, valid, where = anchor_targets(ee, flag, camera, anchors=3)
    np.testing.assert_allclose(where[:2], ee[[10, 22]], atol=1e-6)
    assert np.isnan(where[2]).all()
    np.testing.assert_allclose(uv[0, 0], camera.project(ee[10])[0][0])
    np.testing.assert_allclose(uv[29, 1], camera.project(ee[22])[0][0])
    assert valid[:11, 0].all() and not valid[11:, 0].any()
    assert valid[:23, 1].all() and not valid[23:, 1].any()
    assert not valid[:, 2].any()  # only two anchors in the episode


def test_the_loss_is_lowest_at_the_target() -> None:
    h = w = 16
    grid = pixel_grid(h, w, torch.device("cpu"), torch.float32)
    target = grid[[37]][None]  # (1, 1, 2): pixel (2, 5)
    on = torch.full((1, 1, h * w), -10.0)
    on[0, 0, 37] = 10.0
    off = torch.full((1, 1, h * w), -10.0)
    off[0, 0, 200] = 10.0
    valid = torch.ones(1, 1, dtype=torch.bool)
    assert anchor_loss(on, (h, w), target, valid, 0.05) < anchor_loss(off, (h, w), target, valid, 0.05)
    assert anchor_loss(off, (h, w), target, ~valid, 0.05).item() == 0.0  # nothing valid: no loss


def squares(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """n 24 x 24 images, each with a red and a blue 3 x 3 square at random places; text token 0 names the
    colour wanted (one-hot: red or blue); the target is that square's centre."""
    images = torch.full((n, 3, 24, 24), 0.6)
    text = torch.zeros(n, 2, 2)
    uv = torch.zeros(n, 1, 2)
    for i in range(n):
        (ry, rx), (by, bx) = torch.randint(0, 21, (2, 2), generator=g).tolist()
        images[i, :, ry : ry + 3, rx : rx + 3] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]
        images[i, :, by : by + 3, bx : bx + 3] = torch.tensor([0.1, 0.1, 0.9])[:, None, None]
        want_red = bool(torch.rand(1, generator=g) < 0.5)
        text[i, 0, 0 if want_red else 1] = 1.0
        y, x = (ry, rx) if want_red else (by, bx)
        uv[i, 0] = torch.tensor([(2 * (x + 1) + 1) / 24 - 1, (2 * (y + 1) + 1) / 24 - 1])
    return images, text, uv


def test_the_head_learns_to_find_the_named_object() -> None:
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    head = AnchorHead(text_dim=2, anchors=1, width=16)
    opt = torch.optim.Adam(head.parameters(), 3e-3)
    mask = torch.ones(32, 2, dtype=torch.bool)
    for _ in range(150):
        images, text, uv = squares(32, g)
        logits, _ = head(images, text, mask)
        loss = anchor_loss(logits, (24, 24), uv, torch.ones(32, 1, dtype=torch.bool), 0.08).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    images, text, uv = squares(64, g)
    with torch.no_grad():
        _, found = head(images, text, torch.ones(64, 2, dtype=torch.bool))
    error_px = ((found - uv).norm(dim=-1) * 12).median()  # normalised units -> pixels of the 24-px image
    assert error_px < 1.0, error_px  # it finds the square the text names, not the other one


def anchored_wam(lambda_anchor: float) -> JointWAM:
    cfg = WAMConfig(
        dim=32, heads=2, layers=3, action_horizon=6, future_frames=2, frame_stride=2, image_size=(32, 32),
        latent="pooled_pixels", latent_resolution=8, latent_patch=4, anchors=2, anchor_width=8,
        lambda_anchor=lambda_anchor, camera=sample_camera(),
    )  # fmt: skip
    return seeded_wam(cfg)


def test_the_wam_trains_the_head_on_its_own_loss_only() -> None:
    batch = random_batch()
    batch.anchor_uv = torch.rand(3, 2, 2) * 2 - 1
    batch.anchor_valid = torch.tensor([[True, True], [False, True], [False, False]])
    wam = anchored_wam(lambda_anchor=0.0)
    out = wam(batch, generator=torch.Generator().manual_seed(0))
    assert "anchor" in out.parts and out.parts["anchor"] > 0
    out.loss.backward()
    head_grads = [p.grad for p in wam.anchor_head.parameters()]  # type: ignore[union-attr]
    assert all(g is None or not g.any() for g in head_grads)  # the action and video losses stop at the tokens
    assert wam.anchor_in.weight.grad is not None and wam.anchor_in.weight.grad.any()  # type: ignore[union-attr]
    wam.zero_grad()
    weighted = anchored_wam(lambda_anchor=1.0)(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(weighted.loss, out.loss + weighted.parts["anchor"])


def test_sampling_reads_the_anchor_positions(monkeypatch: pytest.MonkeyPatch) -> None:
    wam = anchored_wam(lambda_anchor=1.0).eval()
    batch = random_batch()
    head = wam.anchors

    def moved(b):  # the head's positions, shifted: the same frame with the objects found elsewhere
        logits, uv = head(b)
        return logits, uv + 0.3

    a1, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0))
    monkeypatch.setattr(wam, "anchors", moved)
    a2, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(a1, a2)
    assert anchor_features(torch.tensor([[[0.5, -0.5]]])).tolist() == [[[0.5, -0.5, 0.25, 0.25, -0.25]]]


def test_a_run_with_anchors_trains_and_reports_their_pixel_error(stage1: tuple[Path, Path]) -> None:
    root, progress = stage1
    run = root.parent / "wam_anchors"
    cfg = dataclasses.replace(TINY_W, anchors=2, anchor_width=8, camera=sample_camera())
    result = train_wam(root, run, progress, cfg, WAMTrainConfig(steps=4, batch_size=4, warmup_steps=0, log_every=1))
    assert all("anchor" in row for row in result.losses)
    metrics = evaluate_wam(run, root, stride=8)
    a = metrics["anchors"]
    assert a["available"] and a["camera_pixels"] == [128, 128]
    assert a["anchor_1"]["frames"] > 0 and a["anchor_2"]["frames"] >= a["anchor_1"]["frames"]  # the release is later
    assert 0.0 <= a["anchor_1"]["within_1px"] <= 1.0 and a["anchor_1"]["median_px"] > 0.0


def test_training_with_anchors_needs_the_camera(stage1: tuple[Path, Path]) -> None:
    root, progress = stage1
    cfg = dataclasses.replace(TINY_W, anchors=2)
    with pytest.raises(DataError, match=r"needs \[model.camera\]"):
        train_wam(root, root.parent / "wam_no_camera", progress, cfg, WAMTrainConfig(steps=2, warmup_steps=0))
