"""scripts/closed_loop_table.py on tiny configs: a row trains, evaluates and lands in the table; a rerun skips it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from wam_helpers import tiny_stage1

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import closed_loop_table  # noqa: E402

WAM_TOML = """
[model]
dim = 16
heads = 2
layers = 3
action_horizon = 4
future_frames = 2
frame_stride = 2
image_size = [32, 32]
latent = "pooled_pixels"
latent_resolution = 8
latent_patch = 4
[model.hpim]
dim = 8
heads = 2
[model.flow]
infer_steps = 2
[train]
steps = 4
batch_size = 4
warmup_steps = 0
checkpoint_every = 2
log_every = 1
"""


def test_a_row_trains_evaluates_and_a_rerun_skips_it(
    sample_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, progress = tiny_stage1(sample_dataset, tmp_path / "base")
    config = tmp_path / "wam.toml"
    config.write_text(WAM_TOML)
    out = tmp_path / "table"
    args = [str(root), "--progress", str(progress), "--out", str(out), "--rows", "prowam", "--wam-config",
            str(config), "--episodes", "2", "--seed", "1000"]  # fmt: skip
    assert closed_loop_table.main(args) == 0
    printed = capsys.readouterr().out
    assert "| prowam |" in printed and "16 (4 x 4)" in printed
    row = json.loads((out / "table.json").read_text())[0]
    assert row["episodes"] == 2 and len(row["success_ci95"]) == 2 and row["trainable_parameters"] > 0
    assert [e["seed"] for e in json.loads((out / "prowam" / "closed_loop.json").read_text())["per_episode"]] == [
        1000,
        1001,
    ]
    assert (out / "prowam" / "loss.csv").read_text().splitlines()[0] == "step,loss"
    assert (out / "loss_curves.png").stat().st_size > 0
    stamp = (out / "prowam" / "closed_loop.json").stat().st_mtime_ns
    assert closed_loop_table.main(args) == 0  # finished: nothing is trained or evaluated again
    assert (out / "prowam" / "closed_loop.json").stat().st_mtime_ns == stamp
    assert "training" not in capsys.readouterr().out
    assert closed_loop_table.main([*args[:5], "--rows", "bogus"]) == 2
    # the image-swap probe reads the same run: one line per pair, then the mean
    import image_swap_probe

    assert image_swap_probe.main([str(out / "prowam" / "run"), str(root), "--frame", "2", "--pairs", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "A with B's image" in lines[0] and lines[-1].startswith("mean shift")
