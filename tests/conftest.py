"""Fixtures shared across the test tree."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "helpers"))  # shared test helpers, e.g. synthetic_logs
SAMPLE = REPO / "sample_data"


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (``-n N``, the README's test command) each worker computes on one thread, and so do
    the processes it starts: N workers share the machine's cores instead of each claiming all of them."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
        import torch

        torch.set_num_threads(1)


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The MCAP sample's first ``sample_episodes.N_TEST_EPISODES`` episodes, ingested once per
    session. Read-only: copy it (``dataset_copy``) to modify."""
    from sample_episodes import mcap_sources

    from prowam_cli.main import main

    out = tmp_path_factory.mktemp("sample") / "dataset"
    srcs = [str(p) for p in mcap_sources()]
    assert main(["ingest", *srcs, "--mapping", str(SAMPLE / "mapping.toml"), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def stage1(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A gate- and prefix-labeled copy of the sample and a tiny stage-1 run on it, shared by every test of
    stage 2, the LeRobot plugin and the tables. Read-only: write runs beside it (``root.parent / NAME``,
    a name of your own) or under ``tmp_path``."""
    from wam_helpers import tiny_stage1

    return tiny_stage1(sample_dataset, tmp_path_factory.mktemp("stage1"))


@pytest.fixture
def dataset_copy(sample_dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the sample dataset."""
    dst = tmp_path / "dataset"
    shutil.copytree(sample_dataset, dst)
    return dst
