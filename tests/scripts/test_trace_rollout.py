"""scripts/trace_rollout.py: the gripper events of a rollout, checked on the scripted expert."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import trace_rollout  # noqa: E402

from prowam_env import ScriptedExpert  # noqa: E402
from prowam_model.wam.closed_loop import make_env  # noqa: E402


def test_the_experts_round_trip_has_one_close_and_one_open_per_leg_on_the_cube() -> None:
    env = make_env("prowam/RoundTrip-v0", {}).unwrapped
    tr = trace_rollout.trace_episode(env, ScriptedExpert(env), seed=1000)
    assert tr.success
    assert [e.close for e in tr.events] == [True, False, True, False]
    assert all(np.linalg.norm(e.offset_mm) < 1.0 for e in tr.events)  # the expert closes and opens on the cube
    assert [e.held for e in tr.events] == [None, 0, None, 0]  # released while held, closed on a free cube
    assert tr.events[1].stages == ("grasp_1", "transport_1")
    assert len(tr.rows) == tr.steps
    assert "2 close and 2 open commands" in trace_rollout.format_trace(tr)[-1]


def test_the_cli_traces_the_expert_and_writes_every_step(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "trace.csv"
    assert trace_rollout.main(["--expert", "--env", "prowam/PickPlace-v0", "--seeds", "3", "--csv", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "seed 3: pick up" in printed and "1 close and 1 open commands" in printed
    rows = list(csv.DictReader(out.open()))
    assert len(rows) > 40 and {r["seed"] for r in rows} == {"3"}
    assert [int(r["step"]) for r in rows] == list(range(len(rows)))


def test_a_run_and_the_expert_are_exclusive(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        trace_rollout.main(["runs/x", "--expert"])
    assert "not both" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        trace_rollout.main(["--expert", "--anchors"])
    assert "give a run" in capsys.readouterr().err


def test_anchors_on_the_experts_events_are_zero_millimetres_off() -> None:
    """Identity: anchors at the pixels of the expert's own gripper events, on the planes of their heights,
    back-project onto those events (and one 10 mm off along x reads 10 mm)."""
    from types import SimpleNamespace

    import torch
    from wam_helpers import sample_camera

    env = make_env("prowam/RoundTrip-v0", {}).unwrapped
    tr = trace_rollout.trace_episode(env, ScriptedExpert(env), seed=1001)
    tcp = np.array([e.tcp for e in tr.events])  # (4, 3)
    cam = sample_camera()
    shifted = tcp.copy()
    shifted[2, 0] += 0.010
    uv, visible = cam.project(shifted)
    assert visible.all()
    wam = SimpleNamespace(cfg=SimpleNamespace(camera=cam), anchor_height=torch.tensor(tcp[:, 2]))
    policy = SimpleNamespace(model=SimpleNamespace(wam=wam), _anchor_uv=torch.tensor(uv)[None])
    errors = trace_rollout.anchor_errors_mm(policy, tr)
    assert errors == pytest.approx([0.0, 0.0, 10.0, 0.0], abs=1e-3)
    with pytest.raises(ValueError, match="no anchor head"):
        trace_rollout.anchor_errors_mm(SimpleNamespace(model=policy.model, _anchor_uv=None), tr)
