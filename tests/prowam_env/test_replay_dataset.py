"""The ingested dataset and ``prowam/PickPlace-v0`` agree: replaying an episode's recorded ``action``
column open loop in the env, reset to that episode's scene, completes every stage.

If the env's dynamics, its scene distribution, the generator's action semantics or ingest's time
grid drift apart, this fails; a trained policy could not be judged against the env otherwise.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from prowam_data.constants import ACTION
from prowam_env.pick_place import STAGES, PickPlaceEnv

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data"


def recorded_actions(dataset: Path) -> dict[int, tuple[int, np.ndarray]]:
    """Per dataset episode: (generator episode index from its source log's name, actions (T, 8))."""
    from prowam_data.dataset import Dataset

    ds = Dataset(dataset).lerobot()
    table = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(table["episode_index"])
    actions = np.asarray(table[ACTION], dtype=np.float64)
    meta = json.loads((dataset / "meta" / "prowam.json").read_text())
    out = {}
    for ep in meta["ingest"]["episodes"]:
        index = int(re.fullmatch(r"episode_(\d+)\.mcap", Path(ep["source"]).name).group(1))
        out[ep["episode_index"]] = (index, actions[ep_col == ep["episode_index"]])
    return out


def replay(env: PickPlaceEnv, seed: int, index: int, actions: np.ndarray) -> dict:
    env.reset(seed=seed, options={"index": index})
    info: dict = {}
    for a in actions:
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    return info


def test_recorded_actions_replay_to_success(sample_dataset: Path) -> None:
    seed = json.loads((SAMPLE / "ground_truth.json").read_text())["seed"]
    episodes = recorded_actions(sample_dataset)
    assert len(episodes) >= 10
    env = PickPlaceEnv()
    for ep, (index, actions) in episodes.items():
        info = replay(env, seed, index, actions)
        assert info["is_success"], f"dataset episode {ep} (generator episode {index}): stages {info['stages']}"
        assert all(info["stages"][s] for s in STAGES)


def test_replay_fails_in_another_scene(sample_dataset: Path) -> None:
    """The check has teeth: episode 0's actions do not solve episode 1's scene (the cube is elsewhere)."""
    seed = json.loads((SAMPLE / "ground_truth.json").read_text())["seed"]
    episodes = recorded_actions(sample_dataset)
    index0, actions0 = episodes[0]
    index1, _ = episodes[1]
    assert index0 != index1
    info = replay(PickPlaceEnv(), seed, index1, actions0)
    assert not info["is_success"]
    assert not info["stages"]["grasp"]
