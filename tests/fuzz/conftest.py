"""Fixtures of the reader fuzz harness: seed logs copied to tmp, and a work directory."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # harness.py and mutators.py (importlib mode)

from mutators import SeedLog, realdata_seeds, sample_seeds  # noqa: E402


@pytest.fixture(scope="session")
def fuzz_seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SeedLog]:
    """Two sample episodes per format, plus shared/realdata's logs when present (read-only: copied)."""
    dst = tmp_path_factory.mktemp("fuzz-seeds")
    return {s.name: s for s in sample_seeds(dst) + realdata_seeds(dst)}


@pytest.fixture
def fuzz_work(tmp_path: Path) -> Path:
    return tmp_path
