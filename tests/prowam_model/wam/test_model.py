"""The stage-2 model: one builder, one loader, the frozen SS-DTPE, and opening runs of either trainer."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from wam_helpers import TINY_W

from prowam_model.checkpoint import CheckpointError
from prowam_model.progress.model import load_progress_run
from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.model import ProWAM, build_prowam, build_wam, load_wam_checkpoint
from prowam_model.wam.runs import load_wam_run


def test_build_wam_freezes_progress_and_sizes_the_wam(stage1: tuple[Path, Path]) -> None:
    _, progress_run = stage1
    _, progress, _ = load_progress_run(progress_run)
    model = build_wam(TINY_W, progress, action_dim=8, state_dim=9)
    assert isinstance(model, ProWAM) and isinstance(model.wam, JointWAM)
    assert (model.wam.action_dim, model.wam.state_dim) == (8, 9)
    assert model.wam.text_dim == progress.encoder.cfg.text_dim
    assert not any(p.requires_grad for p in model.progress.parameters())
    model.train()
    assert model.wam.training and not model.progress.training  # frozen: never in training mode


def test_a_run_config_rebuilds_the_trained_model(stage2: Path) -> None:
    config, model, ckpt = load_wam_checkpoint(stage2)
    assert ckpt.name == "000060" and not model.training
    rebuilt = build_prowam(json.loads((stage2 / "config.json").read_text()))
    assert rebuilt.state_dict().keys() == model.state_dict().keys()
    assert WAMConfig.from_dict(config["model"]) == model.wam.cfg
    earlier = load_wam_checkpoint(stage2, stage2 / "checkpoints" / "000030")[1]
    changed = [k for k, v in model.wam.state_dict().items() if not torch.equal(v, earlier.wam.state_dict()[k])]
    assert changed  # the checkpoint named is the one loaded
    for k, v in model.progress.state_dict().items():
        assert torch.equal(v, earlier.progress.state_dict()[k]), k


def test_config_round_trip_refuses_unknown_and_mistyped_keys() -> None:
    data = TINY_W.to_dict()
    assert isinstance(data["image_size"], list) and isinstance(data["hpim"], dict)
    assert WAMConfig.from_dict(json.loads(json.dumps(data))) == TINY_W
    with pytest.raises(ValueError, match=r"unknown key layerz in \[WAMConfig\]"):
        WAMConfig.from_dict({**data, "layerz": 4})
    with pytest.raises(ValueError, match=r"\[WAMConfig.hpim\] dim = 'wide' should be int"):
        WAMConfig.from_dict({**data, "hpim": {**data["hpim"], "dim": "wide"}})


def test_load_wam_run_opens_prowam_runs_and_refuses_others(stage1: tuple[Path, Path], stage2: Path,
                                                          tmp_path: Path) -> None:  # fmt: skip
    config, model, ckpt = load_wam_run(stage2)
    assert config["stage"] == "wam" and ckpt == (stage2 / "checkpoints" / "last").resolve()
    with pytest.raises(CheckpointError, match="not a wam \\(stage 2\\) one"):
        load_wam_run(stage1[1])
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_wam_run(tmp_path)


def test_load_progress_run_takes_a_run_a_checkpoint_or_its_pretrained_model(stage1: tuple[Path, Path],
                                                                           tmp_path: Path) -> None:  # fmt: skip
    _, run = stage1
    ckpt = (run / "checkpoints" / "last").resolve()
    for path in (run, ckpt, ckpt / "pretrained_model"):
        _, model, found = load_progress_run(path)
        assert found == ckpt and not model.training
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, symlinks=True)
    (copy / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError):
        load_progress_run(copy)
