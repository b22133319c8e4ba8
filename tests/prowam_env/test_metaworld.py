"""Meta-World through prowam's evaluator: LeRobot's env object, the dataset's keys, a step cap, S_k."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("metaworld")

from prowam_data.constants import OBS_STATE  # noqa: E402
from prowam_env import rollout  # noqa: E402
from prowam_env.errors import EnvError  # noqa: E402
from prowam_env.metaworld import IMAGE_KEY, MetaworldTask  # noqa: E402


class Expert:
    """Meta-World's scripted expert on the underlying env's state, as a prowam policy."""

    def __init__(self, env: MetaworldTask) -> None:
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        assert instruction == self.env.task
        raw = self.env.inner._env._get_obs()
        return np.clip(self.env.inner.expert_policy.get_action(raw), -1.0, 1.0)[None]


class Still:
    def reset(self) -> None:
        pass

    def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
        return np.zeros((1, 4))


def test_the_expert_completes_every_stage_and_frames_are_lerobots() -> None:
    env = gym.make("prowam/Metaworld-pick-place-v3").unwrapped
    obs, info = env.reset(seed=3)
    assert set(obs) == {IMAGE_KEY, OBS_STATE} and obs[OBS_STATE].shape == (4,)
    assert info["task"] == "Pick and place a puck to a goal"
    from lerobot.envs.metaworld import MetaworldEnv

    theirs = MetaworldEnv(task="pick-place-v3", obs_type="pixels_agent_pos")
    ref, _ = theirs.reset(seed=3)
    np.testing.assert_array_equal(obs[IMAGE_KEY], ref["pixels"])  # the evaluator's own frame
    np.testing.assert_array_equal(obs[OBS_STATE], ref["agent_pos"])
    theirs.close()
    result = rollout(env, Expert(env), episodes=2, seed=0)
    assert result.success_rate == 1.0 and result.stage_completion == [1.0, 1.0, 1.0]
    assert all(45 <= e.steps <= 60 for e in result.episodes)
    env.close()


def test_a_policy_that_never_moves_is_cut_at_max_steps_with_no_stage() -> None:
    env = MetaworldTask("pick-place-v3", max_steps=12)
    result = rollout(env, Still(), episodes=1, seed=0)
    (ep,) = result.episodes
    assert ep.steps == 12 and not ep.success and ep.stages == (False, False, False)
    env.close()
    with pytest.raises(EnvError, match="unknown Meta-World task 'pick-place-v9'"):
        MetaworldTask("pick-place-v9")
    with pytest.raises(EnvError, match="max_steps must be >= 1, got 0"):
        MetaworldTask("pick-place-v3", max_steps=0)


def test_the_default_step_cap_is_three_times_the_tasks_longest_demonstration() -> None:
    from prowam_env.metaworld import DEFAULT_MAX_STEPS, EXPERT_STEPS_MAX

    for task, expected in (("shelf-place-v3", 3 * EXPERT_STEPS_MAX["shelf-place-v3"]), ("reach-v3", DEFAULT_MAX_STEPS)):
        env = gym.make(f"prowam/Metaworld-{task}").unwrapped
        assert env.max_steps == expected
        env.close()
    assert EXPERT_STEPS_MAX["shelf-place-v3"] > EXPERT_STEPS_MAX["pick-place-v3"]  # a longer task, a longer cap


def test_a_prowam_policy_trained_on_recorded_episodes_steps_lerobots_env(tmp_path) -> None:  # noqa: ANN001
    """Recorder -> ingest -> labels -> both stages (tiny) -> ProWAMPolicy stepping LeRobot's MetaworldEnv."""
    import sys
    from pathlib import Path

    from wam_helpers import TINY_P, TINY_W

    from prowam_cli.main import main
    from prowam_model.progress.train import TrainConfig, train_progress
    from prowam_model.wam.policy import ProWAMPolicy
    from prowam_model.wam.train import WAMTrainConfig, train_wam

    repo = Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(repo / "scripts"))
    import record_metaworld

    logs, ds = tmp_path / "logs", tmp_path / "ds"
    assert record_metaworld.main(["--task", "pick-place-v3", "--episodes", "2", "--out", str(logs)]) == 0
    mapping, labels = repo / "configs" / "metaworld" / "mapping.toml", repo / "configs" / "metaworld" / "labels.toml"
    assert main(["ingest", str(logs), "--mapping", str(mapping), "--out", str(ds), "--no-progress"]) == 0
    assert main(["label-gates", str(ds), "--config", str(labels), "--no-plots"]) == 0
    assert main(["label-prefix", str(ds)]) == 0
    progress = tmp_path / "progress"
    train_progress(ds, progress, TINY_P, TrainConfig(steps=2, batch_size=2, window=4, checkpoint_every=2, log_every=1))
    run = tmp_path / "wam"
    train_wam(ds, run, progress, TINY_W, WAMTrainConfig(steps=2, batch_size=2, warmup_steps=0, checkpoint_every=2))
    policy = ProWAMPolicy.from_run(run, seed=0)
    env = MetaworldTask("pick-place-v3", max_steps=5)
    seen: list[np.ndarray] = []

    class Recorded:  # the policy, with the actions it sends kept
        def reset(self) -> None:
            policy.reset()

        def act(self, observation: Mapping[str, np.ndarray], instruction: str) -> np.ndarray:
            assert instruction == "Pick and place a puck to a goal" and observation[IMAGE_KEY].shape == (480, 480, 3)
            action = policy.act(observation, instruction)
            seen.append(np.asarray(action))
            return action

    result = rollout(env, Recorded(), episodes=1, seed=100)
    env.close()
    (ep,) = result.episodes
    assert ep.steps == 5 and len(seen) == 5
    assert all(a.shape[-1] == 4 and np.isfinite(a).all() for a in seen)  # the env's 4-d action, from the policy


@pytest.mark.parametrize("seed", [3, 11])
def test_the_camera_calibration_projects_the_object_where_the_frame_shows_it(seed: int) -> None:
    import cv2

    from prowam_env.metaworld import camera_calibration
    from prowam_model.wam.anchors import CameraConfig

    env = MetaworldTask("pick-place-v3")
    obs, _ = env.reset(seed=seed)
    camera = CameraConfig(**camera_calibration(env))
    inner = env.inner._env
    obj = inner._get_pos_objects().copy()
    inner._set_obj_xyz(obj + np.array([0.0, 0.0, -1.0]))  # the puck under the table: out of the frame
    without = env.inner.render()  # LeRobot's own render, flipped as its observations are
    env.close()
    moved = np.abs(obs[IMAGE_KEY].astype(int) - without.astype(int)).sum(axis=2) > 30  # (H, W)
    n, _, stats, centres = cv2.connectedComponentsWithStats(moved.astype(np.uint8))
    blobs = centres[1:][stats[1:, cv2.CC_STAT_AREA] >= 20]  # (N, 2) x, y of what changed: the puck and more
    (uv,), (inside,) = camera.project(obj[None])
    uv_px = ((uv + 1.0) * np.array([camera.width, camera.height]) - 1.0) / 2.0
    assert inside and np.linalg.norm(blobs - uv_px, axis=1).min() < 4  # on the puck's pixels, within 4 px of 480
    flipped = np.array([camera.width - 1, camera.height - 1]) - uv_px  # where an unflipped calibration would put it
    assert np.linalg.norm(blobs - flipped, axis=1).min() > 30
    assert camera.width == camera.height == 480 and camera.cx == 239.5


def test_the_metaworld_recipe_carries_the_envs_camera() -> None:
    from pathlib import Path

    from prowam_env.metaworld import camera_calibration
    from prowam_model.wam.train import load_wam_config

    model_cfg, _ = load_wam_config(Path(__file__).resolve().parents[2] / "configs" / "metaworld" / "wam_anchors.toml")
    for task in ("pick-place-v3", "shelf-place-v3"):
        env = MetaworldTask(task)
        env.reset(seed=0)
        calibration = camera_calibration(env)
        env.close()
        for key, value in calibration.items():
            np.testing.assert_allclose(getattr(model_cfg.camera, key), value, atol=1e-9, err_msg=f"{task} {key}")
    assert model_cfg.anchors == 2 and model_cfg.action_space == "joint" and not model_cfg.anchor_frame


def test_frames_can_be_resized_as_ingest_resizes_them() -> None:
    from prowam_data.readers import resize_image

    full, small = MetaworldTask("pick-place-v3"), MetaworldTask("pick-place-v3", image_size=128)
    a, _ = full.reset(seed=5)
    b, _ = small.reset(seed=5)
    assert small.observation_space[IMAGE_KEY].shape == (128, 128, 3) and b[IMAGE_KEY].shape == (128, 128, 3)
    np.testing.assert_array_equal(b[IMAGE_KEY], resize_image(a[IMAGE_KEY], 128, 128))
    assert small.render().shape == (480, 480, 3)  # videos keep the evaluator's frame
    full.close()
    small.close()
    with pytest.raises(EnvError, match=r"image_size must be a size in pixels or \[height, width\], got \[0, 5\]"):
        MetaworldTask("pick-place-v3", image_size=[0, 5])
