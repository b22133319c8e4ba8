"""Checkpoints load only from safetensors + JSON: a pickle gets a one-line refusal."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch

from prowam_cli.main import main
from prowam_model.checkpoint import CheckpointError, load_weights, save_checkpoint


def make_checkpoint(run: Path) -> Path:
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters())
    return save_checkpoint(run, 1, model, {"stage": "progress"}, opt, {}, {})


def test_roundtrip_and_last_link(tmp_path: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "run")
    assert (tmp_path / "run" / "checkpoints" / "last").resolve() == ckpt
    model = torch.nn.Linear(3, 2)
    load_weights(model, ckpt)
    with pytest.raises(CheckpointError, match="weights do not fit the model"):
        load_weights(torch.nn.Linear(4, 2), ckpt)


def test_pickled_weights_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = make_checkpoint(tmp_path / "run")
    weights = ckpt / "pretrained_model" / "model.safetensors"
    weights.write_bytes(pickle.dumps({"weight": [1, 2, 3]}))  # a pickle under the safetensors name
    assert main(["eval", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a safetensors file" in err and str(weights) in err
    weights.unlink()
    torch.save({"weight": torch.zeros(2, 3)}, ckpt / "pretrained_model" / "model.pt")
    assert main(["eval", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "no safetensors weights (found model.pt: pickled checkpoints are never loaded)" in err


def test_run_without_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", str(tmp_path)]) == 1
    assert "no checkpoint" in capsys.readouterr().err
