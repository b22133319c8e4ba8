"""Each subcommand on inputs it cannot use: exit code 1 and one line on stderr naming the input.

The successful paths of every command run in the tests of the layer they drive
(tests/prowam_data/..., tests/prowam_model/...); these check what the CLI itself adds.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from prowam_cli.main import main

REPO = Path(__file__).resolve().parents[2]


def _one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith("prowam: error: ") and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, err
    return err


def test_ingest_without_a_readable_mapping(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["ingest", str(REPO / "sample_data" / "mcap"), "--mapping", str(tmp_path / "none.toml")]
    assert main([*args, "--out", str(tmp_path / "ds")]) == 1
    _one_line_error(capsys, "none.toml")
    assert not (tmp_path / "ds").exists()


def test_ingest_of_a_path_that_is_not_a_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    args = ["ingest", str(junk), "--mapping", str(REPO / "sample_data" / "mapping.toml"), "--out", str(tmp_path / "ds")]
    assert main(args) == 1
    _one_line_error(capsys, "junk.bag")


@pytest.mark.parametrize("command", ["label-gates", "label-prefix"])
def test_labelers_on_a_folder_that_is_not_a_dataset(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([command, str(tmp_path)]) == 1
    _one_line_error(capsys, str(tmp_path))


def test_train_on_a_folder_that_is_not_a_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path), "--stage", "progress", "--out", str(tmp_path / "run")]) == 1
    _one_line_error(capsys, str(tmp_path))


def test_train_with_a_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nsteps = 'many'\n")
    args = ["train", str(tmp_path), "--stage", "progress", "--out", str(tmp_path / "run"), "--config", str(bad)]
    assert main(args) == 1
    _one_line_error(capsys, "bad.toml", "[train] steps = 'many' should be int")


def test_train_stage_wam_needs_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path), "--stage", "wam", "--out", str(tmp_path / "run")]) == 1
    _one_line_error(capsys, "needs --progress")


@pytest.mark.parametrize("stage", ["progress", "wam"])
def test_eval_of_a_folder_that_is_not_a_run(stage: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", str(tmp_path), str(tmp_path), "--stage", stage]) == 1
    _one_line_error(capsys, str(tmp_path))


def test_export_of_a_folder_that_is_not_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    _one_line_error(capsys, str(tmp_path))
    assert not (tmp_path / "out").exists()


def test_inspect_a_log_lists_its_topics(capsys: pytest.CaptureFixture[str]) -> None:
    log = sorted((REPO / "sample_data" / "mcap").glob("*.mcap"))[0]
    assert main(["inspect", str(log)]) == 0
    out = capsys.readouterr().out
    assert "/joint_states" in out and "sensor_msgs/msg/JointState" in out
