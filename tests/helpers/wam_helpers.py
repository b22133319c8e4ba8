"""Tiny configs and a labeled sample copy with a tiny stage-1 run, shared by the stage-2 tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from prowam_cli.main import main
from prowam_env.world import make_camera
from prowam_model.progress.ss_dtpe import SSDTPEConfig
from prowam_model.progress.train import TrainConfig, train_progress
from prowam_model.wam.anchors import CameraConfig
from prowam_model.wam.flow import FlowConfig
from prowam_model.wam.hpim import HPIMConfig
from prowam_model.wam.joint_wam import JointWAM, WAMBatch, WAMConfig

REPO = Path(__file__).resolve().parents[2]
TINY_P = SSDTPEConfig.cpu_preset(
    hidden=16, heads=2, ffn_mult=2, progress_tokens=2, mamba_state=4, obs_channels=8, image_size=(32, 32), temp_dim=8
)
TINY_W = WAMConfig(
    dim=16, heads=2, ffn_mult=2, layers=3, action_horizon=4, future_frames=2, frame_stride=2, image_size=(32, 32),
    latent="pooled_pixels", latent_resolution=8, latent_patch=4, hpim=HPIMConfig(dim=8, heads=2),
    flow=FlowConfig(infer_steps=2),
)  # fmt: skip


def labeled_copy(sample_dataset: Path, dst: Path) -> Path:
    """``sample_dataset`` copied to ``dst`` with gate labels (sample_data/labels.toml) and prefix targets."""
    shutil.copytree(sample_dataset, dst)
    assert main(["label-gates", str(dst), "--config", str(REPO / "sample_data" / "labels.toml")]) == 0
    assert main(["label-prefix", str(dst)]) == 0
    return dst


def tiny_stage1(sample_dataset: Path, base: Path, text_encoder: str = "minilm") -> tuple[Path, Path]:
    """A labeled copy in ``base/dataset`` and a 4-step TINY_P stage-1 run on it in ``base/progress``."""
    root = labeled_copy(sample_dataset, base / "dataset")
    run = base / "progress"
    cfg = TrainConfig(steps=4, batch_size=2, window=4, checkpoint_every=4, log_every=1, text_encoder=text_encoder)
    train_progress(root, run, TINY_P, cfg)
    return root, run


def random_batch(b: int = 3, text_len: int = 6) -> WAMBatch:
    """A seeded batch for random_wam: padded text, one future frame past an episode end."""
    g = torch.Generator().manual_seed(3)
    lengths = torch.tensor([text_len, text_len - 2, text_len - 1])[:b]
    return WAMBatch(
        image=torch.rand(b, 3, 32, 32, generator=g),
        future_images=torch.rand(b, 2, 3, 32, 32, generator=g),
        future_valid=torch.tensor([[True, True], [True, False], [True, True]])[:b],
        state=torch.randn(b, 5, generator=g),
        text=torch.randn(b, text_len, 10, generator=g),
        text_mask=torch.arange(text_len)[None] < lengths[:, None],
        z=torch.randn(b, 4, 12, generator=g),
        z_prev=torch.randn(b, 4, 12, generator=g),
        prev_action=torch.randn(b, 3, generator=g),
        t_norm=torch.rand(b, generator=g),
        actions=torch.randn(b, 6, 3, generator=g),
        action_valid=torch.ones(b, 6, dtype=torch.bool),
        gate_target=torch.tensor([1.0, 0.0, 1.0])[:b],
        gate_valid=torch.tensor([True, True, False])[:b],
    )


def random_wam(variant: str = "prowam", progress_routing_context: bool = False, **hpim: object) -> JointWAM:
    """A small seeded JointWAM whose adaLN blocks are open (not the zero start), on random_batch's sizes."""
    cfg = WAMConfig(
        dim=32, heads=2, layers=4, action_horizon=6, future_frames=2, frame_stride=2, image_size=(32, 32),
        latent="pooled_pixels", latent_resolution=8, latent_patch=4, variant=variant,
        progress_routing="hpim+context" if progress_routing_context else "hpim",
        hpim=HPIMConfig(dim=16, heads=2, **hpim),
    )  # fmt: skip
    return seeded_wam(cfg)


def seeded_wam(cfg: WAMConfig) -> JointWAM:
    """A JointWAM of ``cfg`` on random_batch's sizes, seeded, its adaLN blocks opened (not the zero start)."""
    torch.manual_seed(4)
    model = JointWAM(cfg, action_dim=3, state_dim=5, text_dim=10, progress_dim=12, progress_tokens=4)
    for layer in model.mot.layers:  # adaLN starts at zero (identity blocks); give the blocks something to do
        for expert in (layer.video, layer.action):
            torch.nn.init.normal_(expert.modulation.weight, std=0.05)
            torch.nn.init.normal_(expert.modulation.bias, std=0.5)
    return model


def sample_camera() -> CameraConfig:
    """The calibration of the camera the sample's generator renders with."""
    cam = make_camera()
    return CameraConfig(
        width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
        T_world_camera=cam.oMc.homogeneous.tolist(),
    )  # fmt: skip


def short_env(max_steps: int = 3) -> str:
    """The sample task cut at ``max_steps`` steps, registered under its own id (other outcomes than
    prowam/PickPlace-v0): rollouts of an untrained policy for tests that need one but not its 200 steps."""
    import gymnasium as gym

    from prowam_env import PickPlaceConfig

    short = f"prowam_test/PickPlace{max_steps}-v0"
    if short not in gym.registry:
        config = PickPlaceConfig(max_steps)
        gym.register(short, entry_point="prowam_env.pick_place:PickPlaceEnv", kwargs={"config": config})
    return short
