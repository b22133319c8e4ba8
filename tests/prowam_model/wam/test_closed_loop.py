"""Closed-loop rollouts of a stage-2 run in prowam/PickPlace-v0 (``prowam eval RUN2 --env``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from prowam_cli.main import main


def test_closed_loop_eval_reports_success_and_stage_completion(
    stage2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cl"
    args = ["eval", str(stage2), "--env", "prowam/PickPlace-v0", "--episodes", "1", "--out", str(out)]
    assert main(args + ["--video", str(tmp_path / "r.mp4")]) == 0
    assert "success rate" in capsys.readouterr().out
    m = json.loads((out / "closed_loop.json").read_text())
    assert m["episodes"] == 1 and set(m["stage_completion"]) == {"S_1", "S_2", "S_3"}
    assert (tmp_path / "r.mp4").stat().st_size > 0


def test_env_kwargs_reach_the_env_and_bad_ones_are_one_line_errors(
    stage2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cl"
    args = ["eval", str(stage2), "--env", "prowam/PickPlace-v0", "--episodes", "1", "--out", str(out)]
    assert main([*args, "--env-kwargs", '{"render_mode": "rgb_array"}']) == 0
    assert json.loads((out / "closed_loop.json").read_text())["env_kwargs"] == {"render_mode": "rgb_array"}
    capsys.readouterr()
    for kwargs, needle in [
        ("{render_mode", "--env-kwargs '{render_mode': not JSON"),
        ("[1, 2]", "must be a JSON object of the env's arguments"),
        ('{"no_such_argument": 1}', "no_such_argument"),
    ]:
        assert main([*args, "--env-kwargs", kwargs]) != 0
        err = capsys.readouterr().err.strip()
        assert needle in err and "\n" not in err, err


def test_a_run_rolls_out_in_a_multi_step_task_with_its_seven_stages(stage2: Path, tmp_path: Path) -> None:
    """The same command on prowam/RoundTrip-v0 (a policy trained on the pick-and-place: it cannot do the
    task, the point is the evaluator): S_1 .. S_7 by the env's stage names."""
    out = tmp_path / "rt"
    args = ["eval", str(stage2), "--env", "prowam/RoundTrip-v0", "--episodes", "1", "--out", str(out)]
    assert main([*args, "--env-kwargs", '{"max_steps": 4}']) == 0
    m = json.loads((out / "closed_loop.json").read_text())
    assert m["stage_names"][:3] == ["grasp_1", "transport_1", "place_1"] and m["stage_names"][-1] == "rest"
    assert list(m["stage_completion"]) == [f"S_{k}" for k in range(1, 8)]
    assert m["per_episode"][0]["steps"] == 4 and m["success_rate"] == 0.0


def test_start_hold_runs_asynchronously_and_needs_a_lead(
    stage2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "hold"
    args = ["eval", str(stage2), "--env", "prowam/RoundTrip-v0", "--episodes", "1", "--out", str(out),
            "--env-kwargs", '{"max_steps": 6}', "--start-hold"]  # fmt: skip
    assert main([*args, "--async-lead", "1"]) == 0
    m = json.loads((out / "closed_loop.json").read_text())
    assert m["start_hold"] is True and m["async_lead"] == 1 and m["per_episode"][0]["steps"] == 6
    capsys.readouterr()
    assert main(args) != 0
    assert "--start-hold needs --async-lead L > 0" in capsys.readouterr().err
