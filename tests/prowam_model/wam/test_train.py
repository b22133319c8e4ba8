"""Stage 2 end to end on the sample with tiny configs: loss falls, SS-DTPE stays bit-identical,
resume is exact, offline eval and the online policy work, bad inputs fail with one line."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from wam_helpers import TINY_W

from prowam_cli.main import main
from prowam_model.wam.train import WAMTrainConfig, train_wam

REPO = Path(__file__).resolve().parents[3]
TINY_T = WAMTrainConfig(steps=60, batch_size=8, lr=3e-3, warmup_steps=0, checkpoint_every=30, log_every=1)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_stage2_loss_falls_and_ss_dtpe_stays_bit_identical(stage1: tuple[Path, Path], stage2: Path) -> None:
    _, progress = stage1
    rows = [json.loads(line) for line in (stage2 / "log.jsonl").read_text().splitlines()]
    first = np.mean([r["act"] + r["vid"] for r in rows[:10]])
    last = np.mean([r["act"] + r["vid"] for r in rows[-10:]])
    assert last < 0.9 * first, (first, last)
    assert all("gate" in r for r in rows)
    p1 = load_file(progress / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    p2 = load_file(stage2 / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    frozen = {k.removeprefix("progress."): v for k, v in p2.items() if k.startswith("progress.")}
    assert frozen.keys() == p1.keys()
    for k, v in p1.items():
        assert torch.equal(frozen[k], v), k  # bit-identical
    assert any(k.startswith("wam.hpim.") for k in p2)


def test_stage1_checkpoint_files_are_untouched_by_stage2(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    root, progress = stage1
    files = sorted(p for p in (progress / "checkpoints").rglob("*") if p.is_file())
    before = {p: _sha(p) for p in files}
    cfg = WAMTrainConfig(steps=3, batch_size=2, warmup_steps=0, checkpoint_every=3, log_every=1)
    train_wam(root, tmp_path / "w", progress, TINY_W, cfg)
    assert {p: _sha(p) for p in files} == before


def test_resume_reaches_the_same_parameters(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    root, progress = stage1
    cfg = WAMTrainConfig(steps=6, batch_size=4, lr=1e-3, warmup_steps=0, checkpoint_every=3, log_every=1)
    train_wam(root, tmp_path / "full", progress, TINY_W, cfg)
    train_wam(root, tmp_path / "part", progress, TINY_W, cfg, stop_after=3)
    train_wam(root, tmp_path / "part", progress, TINY_W, cfg, resume=True)
    a = load_file(tmp_path / "full" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    b = load_file(tmp_path / "part" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_bad_inputs_fail_with_one_line(
    stage1: tuple[Path, Path], sample_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, progress = stage1
    assert main(["train", str(root), "--stage", "wam", "--out", str(tmp_path / "a")]) == 1
    assert "needs --progress" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nlayers = 0\n")
    args = ["train", str(root), "--stage", "wam", "--progress", str(progress), "--out", str(tmp_path / "b")]
    assert main(args + ["--config", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "wam.layers must be >= 1" in err and err.count("\n") == 1
    bad.write_text("[model]\nlayerz = 4\n")
    assert main(args + ["--config", str(bad)]) == 1
    assert "layerz" in capsys.readouterr().err
    assert main(["train", str(sample_dataset), "--stage", "wam", "--progress", str(progress), "--out",
                 str(tmp_path / "c")]) == 1  # fmt: skip
    assert "label-" in capsys.readouterr().err
    assert main(["train", str(root), "--stage", "wam", "--progress", str(tmp_path), "--out", str(tmp_path / "d")]) == 1
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nothing"), "--env", "prowam/PickPlace-v0"]) == 2


def test_the_cpu_config_file_is_the_default() -> None:
    from prowam_model.wam.train import load_wam_config

    assert load_wam_config(REPO / "configs" / "wam_cpu.toml") == load_wam_config(None)


def test_autoencoder_latent_is_fitted_on_training_frames_frozen_saved_and_reused(
    stage1: tuple[Path, Path], tmp_path: Path
) -> None:
    import dataclasses

    from prowam_model.wam.latents import AutoencoderConfig
    from prowam_model.wam.policy import ProWAMPolicy

    root, progress = stage1
    ae_cfg = AutoencoderConfig(width=4, latent_channels=2, downsample=4, token_patch=2, steps=5, batch_size=4)
    cfg = dataclasses.replace(TINY_W, latent="autoencoder", autoencoder=ae_cfg)
    train = WAMTrainConfig(steps=6, batch_size=4, warmup_steps=0, checkpoint_every=3, log_every=1)
    run = tmp_path / "ae"
    train_wam(root, run, progress, cfg, train, stop_after=3)
    saved = json.loads((run / "autoencoder" / "config.json").read_text())
    split = json.loads((progress / "split.json").read_text())
    assert saved["train_episodes"] == split["train"] and saved["image_size"] == [32, 32]
    ae = load_file(run / "autoencoder" / "model.safetensors")
    first = load_file(run / "checkpoints" / "000003" / "pretrained_model" / "model.safetensors")
    mtime = (run / "autoencoder" / "model.safetensors").stat().st_mtime_ns
    train_wam(root, run, progress, cfg, train, resume=True)
    assert (run / "autoencoder" / "model.safetensors").stat().st_mtime_ns == mtime  # reused, not retrained
    last = load_file(run / "checkpoints" / "000006" / "pretrained_model" / "model.safetensors")
    for k, v in ae.items():  # frozen: every checkpoint holds the fitted autoencoder unchanged
        assert torch.equal(first[f"wam.latents.{k}"], v) and torch.equal(last[f"wam.latents.{k}"], v), k
    assert bool(last["wam.latents.fitted"])
    assert any(not torch.equal(first[k], last[k]) for k in first if k.startswith("wam.mot."))  # the WAM trained
    policy = ProWAMPolicy.from_run(run)
    obs = {"observation.images.front": np.zeros((128, 128, 3), np.uint8), "observation.state": np.zeros(9, np.float32)}
    assert policy.act(obs, "pick up the red cube and place it on the blue plate").shape == (
        TINY_W.action_horizon // 2,
        8,
    )


def test_state_noise_changes_training_and_is_refused_when_negative(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    root, progress = stage1
    base = WAMTrainConfig(steps=2, batch_size=4, warmup_steps=0, checkpoint_every=2, log_every=1)
    import dataclasses

    noisy = dataclasses.replace(base, state_noise_std=0.5)
    train_wam(root, tmp_path / "a", progress, TINY_W, base)
    train_wam(root, tmp_path / "b", progress, TINY_W, noisy)
    loss = [json.loads((tmp_path / r / "log.jsonl").read_text().splitlines()[-1])["act"] for r in "ab"]
    assert loss[0] != loss[1]
    with pytest.raises(ValueError, match="state_noise_std = -0.1 must be >= 0"):
        dataclasses.replace(base, state_noise_std=-0.1)
