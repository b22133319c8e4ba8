"""``prowam export``: a ``prowam train --stage wam`` run as a LeRobot prowam checkpoint that LeRobot's
``lerobot-eval`` runs and that opens back as the same model and normalisation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_helpers import lerobot_eval
from wam_helpers import TINY_W

from prowam_cli.main import main
from prowam_model.wam.runs import load_wam_run
from prowam_model.wam.train import WAMTrainConfig, train_wam

pytestmark = pytest.mark.filterwarnings("ignore:CUDA is not available:UserWarning")


@pytest.fixture(scope="module")
def exported(stage1: tuple[Path, Path]) -> tuple[Path, Path]:
    """(a tiny stage-2 run, its export by the CLI)."""
    root, progress = stage1
    run = root.parent / "export_wam"
    train_wam(root, run, progress, TINY_W, WAMTrainConfig(steps=2, batch_size=4, warmup_steps=0, checkpoint_every=2))
    out = root.parent / "export_wam_lerobot"
    assert main(["export", str(run), "--out", str(out)]) == 0
    return run, out


def test_the_export_opens_as_the_same_model_and_normalisation(exported: tuple[Path, Path]) -> None:
    run, out = exported
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        p.name for p in out.iterdir()
    }
    assert json.loads((out / "config.json").read_text())["type"] == "prowam"
    config, model, _ = load_wam_run(run)
    back, model_back, _ = load_wam_run(out)  # through the LeRobot checkpoint reader
    assert back["format"] == "lerobot" and back["model"] == config["model"]
    a, b = model.state_dict(), model_back.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for key in ("state_norm", "action_norm"):  # LeRobot's (x - mean) / (std + 1e-8) against the run's
        np.testing.assert_allclose(back[key]["mean"], config[key]["mean"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(back[key]["std"], config[key]["std"], rtol=1e-6, atol=1e-7)


def test_lerobot_eval_runs_the_exported_run(exported: tuple[Path, Path], tmp_path: Path) -> None:
    _, folder = exported
    info = lerobot_eval(folder, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 1


def test_export_refuses_a_non_empty_folder_and_a_missing_run(
    exported: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run, folder = exported
    assert main(["export", str(run), "--out", str(folder)]) == 1
    assert "exists and is not empty" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("prowam: error:") and "nothing" in err
