"""``prowam train`` on inputs it cannot use. Exit code 1 and one line on stderr naming the input."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import one_line_error

from prowam_cli.main import main


def test_train_on_a_folder_that_is_not_a_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path), "--stage", "progress", "--out", str(tmp_path / "run")]) == 1
    one_line_error(capsys, str(tmp_path))


def test_train_with_a_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nsteps = 'many'\n")
    args = ["train", str(tmp_path), "--stage", "progress", "--out", str(tmp_path / "run"), "--config", str(bad)]
    assert main(args) == 1
    one_line_error(capsys, "bad.toml", "[train] steps = 'many' should be int")


def test_train_stage_wam_needs_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path), "--stage", "wam", "--out", str(tmp_path / "run")]) == 1
    one_line_error(capsys, "needs --progress")
