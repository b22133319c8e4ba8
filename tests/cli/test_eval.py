"""``prowam eval`` on a folder that is not a run. Exit code 1 and one line on stderr naming the input."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import one_line_error

from prowam_cli.main import main


@pytest.mark.parametrize("stage", ["progress", "wam"])
def test_eval_of_a_folder_that_is_not_a_run(stage: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", str(tmp_path), str(tmp_path), "--stage", stage]) == 1
    one_line_error(capsys, str(tmp_path))
