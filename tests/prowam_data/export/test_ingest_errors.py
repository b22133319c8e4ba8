"""Bad input: one line on stderr naming the file and the problem, exit 1, nothing at --out."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from prowam_cli.main import main
from prowam_data.constants import PROWAM_META_FILE
from prowam_data.fsutil import exclusive_lock

WriteEpisode = Callable[..., Path]  # the write_episode fixture of conftest.py


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def ingest_args(src: Path | list[Path], mapping: Path, out: Path, *extra: str) -> list[str]:
    srcs = src if isinstance(src, list) else [src]
    return ["ingest", *map(str, srcs), "--mapping", str(mapping), "--out", str(out), *extra]


def truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "mcap"])
def test_good_log_ingests(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]
) -> None:
    log = write_episode("good", fmt)
    rc, out, err = run_cli(ingest_args(log, mapping_file, tmp_path / "ds"), capsys)
    assert rc == 0, err
    # 1.5 s at 10 fps; /cmd has no header, its receive times start 500 ns late, so the grid
    # starts there and the last frame (1.5 s later) is past the last header-stamped state
    assert "1 episodes, 15 frames" in out
    meta = json.loads((tmp_path / "ds" / PROWAM_META_FILE).read_text())
    assert meta["ingest"]["episodes"][0]["task"] == "move"


CASES = {
    "truncated": (dict(), "ros1", "truncated|damaged|invalid"),
    "missing topic": (dict(drop_topic="/cmd"), "ros1", "/cmd"),
    "wrong dimensions": (dict(short_joints_at=5), "ros1", "message 5 lacks joint j3"),
    "non-monotonic": (dict(back_at=10), "ros1", "non-monotonic stamps on /joint_states: message 10"),
    "nan": (dict(nan_at=7), "mcap", "NaN or inf in /joint_states .* at message 7"),
    "corrupt jpeg": (dict(corrupt_jpeg_at=3), "ros2-sqlite3", "/cam/compressed.*(decode|corrupt)"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_log_fails_cleanly(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    knobs, fmt, match = CASES[case]
    log = write_episode("bad", fmt, **knobs)
    if case == "truncated":
        truncate(log)
    out = tmp_path / "ds"
    rc, _, err = run_cli(ingest_args(log, mapping_file, out), capsys)
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(log) in lines[0]
    assert re.search(match, lines[0], flags=re.I), lines[0]
    assert not out.exists()


@pytest.mark.parametrize(("content", "match"), [(b"", "empty file"), (b"just some notes\n" * 10, "not a ROS1 bag")])
def test_empty_and_non_bag_files(
    tmp_path: Path, mapping_file: Path, content: bytes, match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "x.bag"
    f.write_bytes(content)
    rc, _, err = run_cli(ingest_args(f, mapping_file, tmp_path / "ds"), capsys)
    assert rc == 1 and len(err.strip().splitlines()) == 1
    assert str(f) in err and match in err
    assert not (tmp_path / "ds").exists()


def test_skip_bad_lands_good_logs(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = [write_episode("a_good"), write_episode("c_good", "mcap")]
    bad_nan = write_episode("b_nan", nan_at=3)
    bad_trunc = truncate(write_episode("d_trunc"))
    out = tmp_path / "ds"
    rc, stdout, _ = run_cli(ingest_args(tmp_path / "logs", mapping_file, out, "--skip-bad"), capsys)
    assert rc == 0
    assert "2 episodes" in stdout
    assert f"skipped: {bad_nan}" in stdout and f"skipped: {bad_trunc}" in stdout
    meta = json.loads((out / PROWAM_META_FILE).read_text())
    assert [e["source"] for e in meta["ingest"]["episodes"]] == [str(p) for p in good]
    assert sorted(s["source"] for s in meta["ingest"]["skipped"]) == [str(bad_nan), str(bad_trunc)]


def test_all_bad_with_skip_bad_fails(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_episode("nan", nan_at=3)
    rc, _, err = run_cli(ingest_args(tmp_path / "logs", mapping_file, tmp_path / "ds", "--skip-bad"), capsys)
    assert rc == 1 and "every input failed" in err
    assert not (tmp_path / "ds").exists()


def test_existing_output_needs_overwrite(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = write_episode("good")
    out = tmp_path / "ds"
    assert run_cli(ingest_args(log, mapping_file, out), capsys)[0] == 0
    before = (out / "meta" / "info.json").read_bytes()
    rc, _, err = run_cli(ingest_args(log, mapping_file, out), capsys)
    assert rc == 1 and "already exists; pass --overwrite" in err
    assert (out / "meta" / "info.json").read_bytes() == before
    # a failing --overwrite run keeps the old dataset
    bad = write_episode("bad", nan_at=2)
    assert run_cli(ingest_args(bad, mapping_file, out, "--overwrite"), capsys)[0] == 1
    assert (out / "meta" / "info.json").read_bytes() == before
    assert run_cli(ingest_args(log, mapping_file, out, "--overwrite"), capsys)[0] == 0


def test_second_writer_is_refused(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = write_episode("good")
    out = tmp_path / "ds"
    with exclusive_lock(out):
        rc, _, err = run_cli(ingest_args(log, mapping_file, out), capsys)
    assert rc == 1 and "another prowam process" in err
    assert not out.exists()
    assert run_cli(ingest_args(log, mapping_file, out), capsys)[0] == 0


def test_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(["ingest"], capsys)
    assert rc == 2 and "missing SRC, --mapping, --out" in err
    with pytest.raises(SystemExit) as info:
        main(["ingest", "--workers"])
    assert info.value.code == 2


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ('[features."observation.images.../../etc"]\ntopic = "/cam/compressed"\n', r"must match \[A-Za-z0-9_.-\]\+"),
        ('[features."../escape"]\ntopic = "/cmd"\n', r"must match \[A-Za-z0-9_.-\]\+"),
        ("[dataset]\nfpz = 3\n", "unknown key fpz"),
    ],
)
def test_unsafe_or_unknown_mapping_keys(
    write_episode: WriteEpisode,
    mapping_file: Path,
    tmp_path: Path,
    extra: str,
    match: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    log = write_episode("good")
    text = mapping_file.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text.replace("[dataset]\nfps = 10\n", "[dataset]\nfps = 10\n" + extra.split("\n", 1)[1])
        if extra.startswith("[dataset]")
        else text + extra
    )
    rc, _, err = run_cli(ingest_args(log, bad, tmp_path / "ds"), capsys)
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert re.search(match, err) and str(bad) in err
    assert not (tmp_path / "ds").exists()


def test_action_derived_as_next_state(
    write_episode: WriteEpisode, mapping_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    log = write_episode("good")
    text = mapping_file.read_text()
    text = text.replace(
        '[features.action]\ntopic = "/cmd"\nfield = "data[0:3]"', '[features.action]\nderive = "next_state"'
    )
    derived = tmp_path / "derived.toml"
    derived.write_text(text)
    rc, _, err = run_cli(ingest_args(log, derived, tmp_path / "ds"), capsys)
    assert rc == 0, err
    table = LeRobotDataset("local/ds", root=tmp_path / "ds", video_backend="pyav").hf_dataset.with_format(None)
    state, action = np.array(table["observation.state"]), np.array(table["action"])
    np.testing.assert_array_equal(action[:-1], state[1:])  # a_t = s_{t+1}
    np.testing.assert_array_equal(action[-1], state[-1])
    meta = json.loads((tmp_path / "ds" / PROWAM_META_FILE).read_text())
    assert meta["ingest"]["episodes"][0]["action_source"].startswith("derived: next observation.state")
