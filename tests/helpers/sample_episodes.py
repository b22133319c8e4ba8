"""The sample episodes the test suite ingests: the first ``N_TEST_EPISODES`` of the committed
sample. The quickstart and the stage-1 probe use all 40; ten keep the README's test command
shorter (tests/conftest.py's ``sample_dataset``).

Imported by tests as ``sample_episodes`` (tests/conftest.py puts this folder on sys.path).
"""

from __future__ import annotations

import json
from pathlib import Path

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data"
N_TEST_EPISODES = 10
# ground truth of the ingested test episodes, in order
GT_EPISODES: list[dict] = json.loads((SAMPLE / "ground_truth.json").read_text())["episodes"][:N_TEST_EPISODES]


def mcap_sources() -> list[Path]:
    """The test episodes' MCAP files, in episode order."""
    return [SAMPLE / "mcap" / f"{ep['name']}.mcap" for ep in GT_EPISODES]
