"""``prowam ingest`` on inputs it cannot use. Exit code 1 and one line on stderr naming the input."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import one_line_error

from prowam_cli.main import main

REPO = Path(__file__).resolve().parents[2]


def test_ingest_without_a_readable_mapping(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["ingest", str(REPO / "sample_data" / "mcap"), "--mapping", str(tmp_path / "none.toml")]
    assert main([*args, "--out", str(tmp_path / "ds")]) == 1
    one_line_error(capsys, "none.toml")
    assert not (tmp_path / "ds").exists()


def test_ingest_of_a_path_that_is_not_a_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    args = ["ingest", str(junk), "--mapping", str(REPO / "sample_data" / "mapping.toml"), "--out", str(tmp_path / "ds")]
    assert main(args) == 1
    one_line_error(capsys, "junk.bag")
