"""Several demonstrations in one log: a String or Bool marker topic, or gaps, cut it into episodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_logs import MAPPING, T0, TYPES, episode_messages

from prowam_cli.main import main
from prowam_data.constants import PROWAM_META_FILE
from prowam_data.export.ingest import work_dir_for
from prowam_data.readers.logwriter import LogMessage, write_log

DEMOS_S = [(0.2, 1.6), (2.0, 3.5), (4.0, 5.8)]  # start / stop of each demonstration
SECONDS = 6.0
FPS = 10


def at(t_s: float) -> int:
    return T0 + round(t_s * 1e9)


def string_markers() -> list[LogMessage]:
    msgs = [LogMessage(at(a), "/demo", {"data": "start"}) for a, _ in DEMOS_S]
    msgs += [LogMessage(at(b), "/demo", {"data": "stop"}) for _, b in DEMOS_S]
    msgs.append(LogMessage(at(1.8), "/demo", {"data": "reset the scene"}))  # neither start nor stop
    return msgs


def bool_markers() -> list[LogMessage]:
    """The recording flag, published at 5 Hz: True inside each demonstration."""
    return [
        LogMessage(at(k / 5) + 7, "/recording", {"data": any(a <= k / 5 < b for a, b in DEMOS_S)})
        for k in range(int(SECONDS * 5) + 1)
    ]


def write(tmp_path: Path, markers: list[LogMessage], types: dict[str, str], fmt: str = "mcap", **knobs: object) -> Path:
    msgs = sorted(episode_messages(SECONDS, **knobs) + markers, key=lambda m: m.t_ns)  # type: ignore[arg-type]
    suffix = {"ros1": ".bag", "mcap": ".mcap"}.get(fmt, "")
    return write_log(tmp_path / "logs" / f"three_demos{suffix}", fmt, {**TYPES, **types}, msgs)


def run(log: Path, mapping_text: str, tmp_path: Path, *extra: str) -> tuple[int, str, str, Path]:
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(mapping_text)
    out = tmp_path / "ds"
    rc = main(["ingest", str(log), "--mapping", str(mapping), "--out", str(out), "--no-progress", *extra])
    return rc, mapping.read_text(), str(out), out


def episodes(out: Path) -> list[dict[str, object]]:
    return json.loads((out / PROWAM_META_FILE).read_text())["ingest"]["episodes"]


def expected_frames(a: float, b: float) -> int:
    return round((b - a) * FPS)  # frames on [a, b) of the 10 fps grid


@pytest.mark.parametrize("fmt", ["mcap", "ros2-sqlite3"])
def test_string_marker_gives_three_episodes(tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]) -> None:
    log = write(tmp_path, string_markers(), {"/demo": "std_msgs/msg/String"}, fmt)
    rc, _, _, out = run(log, MAPPING + '[episodes]\nsplit = "topic"\ntopic = "/demo"\n', tmp_path)
    assert rc == 0, capsys.readouterr().err
    eps = episodes(out)
    assert [e["source"] for e in eps] == [f"{log}#{k}" for k in range(3)]
    assert all(e["task"] == "move" for e in eps)  # the task text sent before the first demonstration
    for e, (a, b) in zip(eps, DEMOS_S, strict=True):
        assert abs(int(e["frames"]) - expected_frames(a, b)) <= 1, (e["frames"], a, b)
        assert at(a) <= e["start_t_ns"] < at(a) + 110_000_000  # each has its own sync report
        assert e["sync"]["t_end_ns"] < at(b)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3
    assert "3 episodes" in capsys.readouterr().out


def test_bool_marker_edges(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write(tmp_path, bool_markers(), {"/recording": "std_msgs/msg/Bool"})
    rc, _, _, out = run(log, MAPPING + '[episodes]\nsplit = "topic"\ntopic = "/recording"\n', tmp_path)
    assert rc == 0, capsys.readouterr().err
    eps = episodes(out)
    assert len(eps) == 3
    for e, (a, b) in zip(eps, DEMOS_S, strict=True):
        assert abs(int(e["frames"]) - expected_frames(a, b)) <= 1


def test_gap_split(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    inside = [m for m in episode_messages(SECONDS) if any(at(a) <= m.t_ns < at(b) for a, b in DEMOS_S)]
    inside.append(LogMessage(T0, "/instruction", {"data": "move"}))
    log = write_log(tmp_path / "logs" / "gaps.mcap", "mcap", TYPES, sorted(inside, key=lambda m: m.t_ns))
    rc, _, _, out = run(log, MAPPING + '[episodes]\nsplit = "gap"\nmin_gap_s = 0.3\n', tmp_path)
    assert rc == 0, capsys.readouterr().err
    assert len(episodes(out)) == 3


def test_marker_with_no_start_fails_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    markers = [LogMessage(at(1.0), "/demo", {"data": "stop"})]
    log = write(tmp_path, markers, {"/demo": "std_msgs/msg/String"})
    rc, _, _, out = run(log, MAPPING + '[episodes]\nsplit = "topic"\ntopic = "/demo"\n', tmp_path)
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert f"{log}: [episodes] finds no demonstration (marker topic /demo has no 'start')" in err
    assert not out.exists()


def test_resume_counts_episodes_of_one_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The third demonstration fails (NaN); once the log is fixed, --resume redoes only that one."""
    types = {"/demo": "std_msgs/msg/String"}
    log = write(tmp_path, string_markers(), types, nan_at=225)  # 4.5 s: inside the third demonstration
    text = MAPPING + '[episodes]\nsplit = "topic"\ntopic = "/demo"\n'
    rc, _, _, out = run(log, text, tmp_path)
    err = capsys.readouterr().err
    assert rc == 1 and f"{log}#2: NaN or inf in /joint_states" in err and "kept" in err
    assert sorted(p.name for p in (work_dir_for(out) / "shards").iterdir()) == ["000000", "000001"]
    write(tmp_path, string_markers(), types)  # the fixed log, same demonstrations
    rc, _, _, out = run(log, text, tmp_path, "--resume")
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    assert "3 episodes" in printed.out and "(2 episodes resumed)" in printed.out
    assert [e["source"] for e in episodes(out)] == [f"{log}#{k}" for k in range(3)]


def test_split_log_with_datatrove_tasks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Each demonstration is a unit of work of the tasks: the same three episodes, in log order."""
    log = write(tmp_path, string_markers(), {"/demo": "std_msgs/msg/String"})
    text = MAPPING + '[episodes]\nsplit = "topic"\ntopic = "/demo"\n'
    rc, _, _, out = run(log, text, tmp_path, "--executor", "local", "--tasks", "2", "--workers", "1")
    assert rc == 0, capsys.readouterr().err
    eps = episodes(out)
    assert [e["source"] for e in eps] == [f"{log}#{k}" for k in range(3)]
    assert [e["episode_index"] for e in eps] == [0, 1, 2]
