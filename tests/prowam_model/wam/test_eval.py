"""Offline evaluation of a stage-2 run on held-out episodes (``prowam eval RUN2 DATASET``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from wam_helpers import TINY_W

from prowam_cli.main import main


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
