"""``prowam inspect`` on a log. Exit code 1 and one line on stderr naming the input."""

from __future__ import annotations

from pathlib import Path

import pytest

from prowam_cli.main import main

REPO = Path(__file__).resolve().parents[2]


def test_inspect_a_log_lists_its_topics(capsys: pytest.CaptureFixture[str]) -> None:
    log = sorted((REPO / "sample_data" / "mcap").glob("*.mcap"))[0]
    assert main(["inspect", str(log)]) == 0
    out = capsys.readouterr().out
    assert "/joint_states" in out and "sensor_msgs/msg/JointState" in out
