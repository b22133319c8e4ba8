"""Fixtures shared across the test tree."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "helpers"))  # shared test helpers, e.g. synthetic_logs
SAMPLE = REPO / "sample_data"


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The MCAP sample ingested once per session. Read-only: copy it (``dataset_copy``) to modify."""
    from prowam_cli.main import main

    out = tmp_path_factory.mktemp("sample") / "dataset"
    assert main(["ingest", str(SAMPLE / "mcap"), "--mapping", str(SAMPLE / "mapping.toml"), "--out", str(out)]) == 0
    return out


@pytest.fixture
def dataset_copy(sample_dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the sample dataset."""
    dst = tmp_path / "dataset"
    shutil.copytree(sample_dataset, dst)
    return dst
