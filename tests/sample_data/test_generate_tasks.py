"""The generator's multi-step tasks (``generate.py --task roundtrip|stack``): logs that ingest and label
with the sample's mapping and label config, a ground truth with every gripper event and each leg's
stages, and recorded actions that replay to success in the tasks' envs."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from prowam_env import MultiStepConfig, MultiStepEnv
from prowam_env.multi_step import stage_names

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_data"
TASKS = ("roundtrip", "stack")


def _load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("prowam_sample_data_generate_tasks", SAMPLE / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


gen = _load_generator()


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One episode of each task at full durations (the env's joint speed limits hold), MCAP only."""
    out = {}
    for task in TASKS:
        folder = tmp_path_factory.mktemp(task)
        assert (
            gen.main(["--task", task, "--episodes", "1", "--seed", "3", "--out", str(folder), "--formats", "mcap"]) == 0
        )
        out[task] = folder
    return out


@pytest.fixture(scope="module")
def dataset(logs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both tasks' episodes in one dataset (a multi-task dataset), with the sample's mapping and gate
    label config."""
    from prowam_cli.main import main

    out = tmp_path_factory.mktemp("tasks") / "dataset"
    srcs = [str(logs[t] / "mcap" / "episode_000.mcap") for t in TASKS]
    assert main(["ingest", *srcs, "--mapping", str(SAMPLE / "mapping.toml"), "--out", str(out), "--no-progress"]) == 0
    assert main(["label-gates", str(out), "--config", str(SAMPLE / "labels.toml")]) == 0
    return out


def test_ground_truth_has_every_gripper_event_and_each_legs_stages(logs: dict[str, Path]) -> None:
    for task in TASKS:
        gt = json.loads((logs[task] / "ground_truth.json").read_text())
        assert gt["task"] == task and gt["seed"] == 3
        (ep,) = gt["episodes"]
        scene, _ = gen.draw_task_episode(task, 3, 0)
        assert ep["instruction"] == scene.instruction
        assert [e["event"] for e in ep["gripper_events"]] == ["close", "open", "close", "open"]
        names = [s["stage"] for s in ep["stages"]]
        assert names == [f"{s}_{k}" for k in (1, 2) for s in ("approach", "grasp", "transport", "place", "retreat")] + [
            "rest"
        ]
        ends = [s["end_s"] for s in ep["stages"]]
        assert ends == sorted(ends) and ends[-1] == pytest.approx(ep["duration_s"])
        assert ep["fk_max_error_m"] < 1e-3 and len(ep["grasp_contact_t_s"]) == 2
        if task == "roundtrip":  # back where it started
            assert ep["cubes"][0]["final_position"] == pytest.approx(ep["cubes"][0]["position"], abs=1e-6)
        else:  # the second cube on the first
            lower, upper = (c["final_position"] for c in ep["cubes"])
            assert upper[:2] == pytest.approx(lower[:2], abs=1e-3)
            assert upper[2] == pytest.approx(lower[2] + gt["episodes"][0]["cube_size_m"], abs=1e-6)


def test_an_unknown_task_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        gen.main(["--task", "juggle", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="task must be one of"):
        gen.generate(tmp_path, episodes=1, task="juggle")


def _episodes(dataset: Path) -> list[dict[str, Any]]:
    from prowam_data.constants import ACTION
    from prowam_data.dataset import Dataset

    ds = Dataset(dataset).lerobot()
    table = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(table["episode_index"])
    actions = np.asarray(table[ACTION], dtype=np.float64)
    meta = json.loads((dataset / "meta" / "prowam.json").read_text())["ingest"]["episodes"]
    tasks = {e["episode_index"]: t for e, t in zip(meta, TASKS, strict=True)}  # ingested in the order given
    return [{"task": tasks[e], "actions": actions[ep_col == e]} for e in sorted(tasks)]


def test_recorded_actions_replay_to_success(dataset: Path) -> None:
    """The dataset's ``action`` column, replayed open loop in each task's env from the logged scene,
    completes every stage: env, generator, action semantics and ingest's grid agree."""
    for ep in _episodes(dataset):
        env = MultiStepEnv(MultiStepConfig(task=ep["task"]))
        env.reset(seed=3, options={"index": 0})
        info: dict = {}
        for a in ep["actions"]:
            _, _, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                break
        assert terminated and info["is_success"], (ep["task"], info["stages"])
        assert list(info["stages"]) == list(stage_names(2))
    # The check has teeth: the round trip's actions in another scene of the task miss the first grasp
    actions = _episodes(dataset)[0]["actions"]
    env = MultiStepEnv(MultiStepConfig(task="roundtrip"))
    env.reset(seed=3, options={"index": 1})
    for a in actions[:100]:  # past the first close and lift
        _, _, _, _, info = env.step(a)
    assert not info["stages"]["grasp_1"]


def test_gate_labels_have_a_transit_phase_between_the_legs(dataset: Path) -> None:
    """The sample's label config (D_pre = D_post = 20 frames) on these episodes: four gripper events
    each, and frames outside every interaction window between the first release and the second close."""
    from prowam_data.constants import GATE_TARGET, INTERACTION
    from prowam_data.dataset import Dataset

    table = Dataset(dataset).lerobot().hf_dataset.with_format(None)
    ep_col = np.asarray(table["episode_index"])
    c = np.asarray(table[INTERACTION], dtype=np.float64).reshape(len(ep_col), -1)[:, 0]
    y = np.asarray(table[GATE_TARGET], dtype=np.float64).reshape(len(ep_col), -1)[:, 0]
    np.testing.assert_allclose(y, 1.0 - c)  # y = 1 - c
    for e in np.unique(ep_col):
        inside = c[ep_col == e] > 0.5
        # interaction, transit, interaction: at least two switches from inside to outside and back
        switches = np.flatnonzero(np.diff(inside.astype(int)) != 0)
        assert len(switches) >= 3 and inside.any() and (~inside).any(), f"episode {e}: switches at {switches}"
        assert inside[switches[0] + 1 : switches[1] + 1].all() and not inside[switches[1] + 1 : switches[2] + 1].any()
