"""``prowam label-gates`` and ``prowam label-prefix`` on a folder that is not a dataset: exit 1, one line."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import one_line_error

from prowam_cli.main import main


@pytest.mark.parametrize("command", ["label-gates", "label-prefix"])
def test_labelers_on_a_folder_that_is_not_a_dataset(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([command, str(tmp_path)]) == 1
    one_line_error(capsys, str(tmp_path))
