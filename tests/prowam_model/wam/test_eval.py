"""Offline evaluation of a stage-2 run on held-out episodes (``prowam eval RUN2 DATASET``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from wam_helpers import TINY_W, short_env

from prowam_cli.main import main
from prowam_data.constants import GATE_TARGET
from prowam_data.dataset import Dataset


def test_offline_eval_writes_metrics_naming_checkpoint_dataset_and_episodes(
    stage1: tuple[Path, Path], stage2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, _ = stage1
    out = tmp_path / "eval"
    assert main(["eval", str(stage2), str(root), "--out", str(out), "--stride", "4"]) == 0
    printed = capsys.readouterr().out
    assert "action chunk" in printed and "gate d_t" in printed
    m = json.loads((out / "metrics.json").read_text())
    config = json.loads((stage2 / "config.json").read_text())
    assert m["episodes"] == config["val_episodes"]
    assert Path(m["checkpoint"]).name == "000060" and m["dataset"] == str(root.resolve())
    assert len(m["action"]["l1_by_step"]) == TINY_W.action_horizon and m["action"]["l1"] > 0
    assert 0.0 <= m["gate"]["accuracy"] <= 1.0 and m["gate"]["frames"] > 0
    assert m["relevance"]["available"] and len(m["relevance"]["all"]["future_frame_share"]) == 2
    assert abs(sum(m["relevance"]["all"]["future_frame_share"]) - 1.0) < 1e-5
    assert (out / "gate.png").stat().st_size > 0 and (out / "relevance.png").stat().st_size > 0


def test_analyses_run_from_the_cli_and_write_their_figures(
    stage2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "att"
    assert main(["eval", str(stage2), "--analysis", "attention", "--out", str(out)]) == 0
    a = json.loads((out / "analysis.json").read_text())
    assert set(a["maps"]) <= {"transit", "contact"} and a["maps"]
    root = json.loads((stage2 / "config.json").read_text())["dataset"]
    y = next(r for r in Dataset(root).episodes([GATE_TARGET]) if r.episode_index == a["episode"]).columns[GATE_TARGET]
    for label, t in a["frames"].items():  # y = 1 - c: transit frames have y = 1, contact frames y = 0
        assert y.reshape(-1)[t] == (1.0 if label == "transit" else 0.0)
    for r in a["maps"].values():
        assert Path(r["png"]).stat().st_size > 0
        assert 0.0 < r["future_mass_with"] <= 1.0 and 0.0 < r["future_mass_without"] <= 1.0
    out = tmp_path / "fp"
    args = ["eval", str(stage2), "--analysis", "future-perturbation", "--out", str(out), "--stride", "8"]
    assert main([*args, "--env", short_env(12), "--episodes", "1"]) == 0  # an untrained policy: 12 steps suffice
    f = json.loads((out / "analysis.json").read_text())
    assert f["groups"] == {"near": [0], "long": [1]}  # TINY_W: 2 future frames
    assert set(f["offline"]) == {"none", "near", "long"}
    assert len(f["offline"]["near"]["l1_by_step"]) == TINY_W.action_horizon
    assert f["offline"]["near"]["l1"] != f["offline"]["none"]["l1"]  # the noise reaches the actions
    assert set(f["closed_loop"]) == {"none", "near", "long"} and "stage_completion_drop" in f["closed_loop"]["long"]
    assert Path(f["png"]) == out / "future_perturbation.png" and Path(f["png"]).stat().st_size > 0
    out = tmp_path / "fs"
    assert main(["eval", str(stage2), "--analysis", "failure-stages", "--out", str(out)]) == 1
    assert "give --env" in capsys.readouterr().err
    assert main(["eval", str(stage2), "--analysis", "failure-stages", "--env", short_env(12),
                 "--episodes", "2", "--out", str(out)]) == 0  # fmt: skip
    s = json.loads((out / "analysis.json").read_text())
    assert sum(s["failure_stages"].values()) == round(s["episodes"] * (1 - s["success_rate"]))
    assert Path(s["png"]) == out / "failure_stages.png" and Path(s["png"]).stat().st_size > 0


def test_horizon_groups_and_failure_counts() -> None:
    from prowam_model.wam.analysis import AnalysisError, failure_stages, horizon_groups

    assert horizon_groups(2) == {"near": [0], "long": [1]}
    assert horizon_groups(5) == {"near": [0], "mid": [1, 2, 3], "long": [4]}
    with pytest.raises(AnalysisError, match="0 future frames"):
        horizon_groups(0)
    eps = [
        {"success": False, "stages": [False, False, False]},
        {"success": False, "stages": [True, False, False]},
        {"success": False, "stages": [True, True, False]},
        {"success": True, "stages": [True, True, True]},
        {"success": False, "stages": [True, False, False]},
    ]
    names = ["grasp", "transport", "place"]
    assert failure_stages(eps, names) == {"grasp": 1, "transport": 2, "place": 1, "after all": 0}
