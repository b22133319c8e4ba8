"""The ``prowam`` entry point: subcommands listed, console script installed."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from prowam_cli.main import build_parser, main

COMMANDS = ("ingest", "label-gates", "label-prefix", "train", "eval", "inspect")


def test_help_lists_every_subcommand() -> None:
    text = build_parser().format_help()
    for cmd in COMMANDS:
        assert f"    {cmd}" in text


def test_inspect_missing_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", str(tmp_path / "nope")]) == 1
    assert "no such file or directory" in capsys.readouterr().err


def test_console_script_runs() -> None:
    exe = Path(sys.executable).parent / "prowam"
    prowam = str(exe) if exe.exists() else shutil.which("prowam")
    assert prowam, "the prowam console script is not installed next to this interpreter"
    res = subprocess.run([prowam, "--version"], capture_output=True, text=True, check=True)
    assert res.stdout.startswith("prowam ")
