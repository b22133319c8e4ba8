"""Tiny configs and a labeled sample copy with a tiny stage-1 run, shared by the stage-2 tests."""

from __future__ import annotations

import shutil
from pathlib import Path

from prowam_cli.main import main
from prowam_model.progress.ss_dtpe import SSDTPEConfig
from prowam_model.progress.train import TrainConfig, train_progress
from prowam_model.wam.flow import FlowConfig
from prowam_model.wam.hpim import HPIMConfig
from prowam_model.wam.joint_wam import WAMConfig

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
