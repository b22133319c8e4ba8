"""The ``lerobot_env_prowam`` plugin: LeRobot finds it with no flag, its env follows LeRobot's observation
conventions and draws the scenes of ``prowam/PickPlace-v0``, the scripted expert succeeds through it, and
``lerobot-eval`` runs a stock ACT checkpoint and a prowam checkpoint on ``--env.type=prowam_pickplace``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot_helpers import lerobot_eval

pytestmark = pytest.mark.filterwarnings("ignore:CUDA is not available:UserWarning")

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def test_lerobot_discovers_the_env_and_the_policy_plugins() -> None:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # what lerobot-train / lerobot-eval call at start-up
    cfg = EnvConfig.get_choice_class("prowam_pickplace")()
    assert cfg.type == "prowam_pickplace" and cfg.fps == 15
    assert PreTrainedConfig.get_choice_class("prowam").__name__ == "ProWAMConfig"


def test_vector_env_observations_follow_lerobot_and_the_expert_succeeds() -> None:
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    import prowam_env
    from lerobot_env_prowam import ProWAMPickPlaceEnv
    from prowam_env.expert import ScriptedExpert

    cfg = ProWAMPickPlaceEnv(episode_length=150)
    features = env_to_policy_features(cfg)
    assert features["observation.images.front"].shape == (3, 128, 128)
    assert features["observation.state"].shape == (9,) and features["action"].shape == (8,)
    vec = make_env(cfg, n_envs=1)["prowam_pickplace"][0]
    try:
        obs, _ = vec.reset(seed=[1234])
        batch = preprocess_observation(obs)
        assert batch["observation.images.front"].shape == (1, 3, 128, 128)
        assert batch["observation.state"].shape == (1, 9)
        assert list(vec.call("task")) == list(vec.call("task_description"))
        assert vec.call("_max_episode_steps")[0] == 150
        # the same scene as prowam/PickPlace-v0 reset with the same seed
        ref = prowam_env.PickPlaceEnv()
        ref_obs, _ = ref.reset(seed=1234)
        assert np.array_equal(obs["pixels"]["front"][0], ref_obs["observation.images.front"])
        assert vec.call("task")[0] == ref.task
        inner = vec.envs[0].unwrapped.unwrapped_env
        expert = ScriptedExpert(inner)
        expert.reset()
        success = False
        for _ in range(150):
            obs, _, terminated, truncated, info = vec.step(expert.act({}, "")[0][None])
            if terminated[0] or truncated[0]:
                success = bool(info["final_info"]["is_success"][0]) if "final_info" in info else False
                break
        assert success
    finally:
        vec.close()


def test_reset_accepts_lerobots_rollout_option_and_refuses_others() -> None:
    from lerobot_env_prowam import LeRobotPickPlace
    from prowam_env.errors import EnvError

    env = LeRobotPickPlace()
    env.reset(seed=3, options={"lerobot_new_rollout": True})
    with pytest.raises(EnvError, match="unknown reset options"):
        env.reset(seed=3, options={"colour": "red"})


def _train_tiny_act(dataset: Path, out: Path) -> Path:
    cmd = [
        _bin("lerobot-train"),
        "--policy.type=act",
        "--policy.pretrained_backbone_weights=null",
        "--policy.dim_model=32",
        "--policy.dim_feedforward=64",
        "--policy.n_heads=2",
        "--policy.n_encoder_layers=1",
        "--policy.chunk_size=4",
        "--policy.n_action_steps=4",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=local/dataset",
        f"--dataset.root={dataset}",
        "--steps=2",
        "--batch_size=2",
        "--save_freq=2",
        "--num_workers=0",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_eval_runs_a_stock_act_checkpoint_on_the_prowam_env(sample_dataset: Path, tmp_path: Path) -> None:
    checkpoint = _train_tiny_act(sample_dataset, tmp_path / "act")
    info = lerobot_eval(checkpoint, tmp_path / "eval")
    overall = info["overall"]
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0


@pytest.mark.parametrize(("env_type", "task"), [("prowam_roundtrip", "roundtrip"), ("prowam_stack", "stack")])
def test_the_multi_step_tasks_are_lerobot_envs_drawing_the_same_scenes(env_type: str, task: str) -> None:
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.import_utils import register_third_party_plugins

    import prowam_env

    register_third_party_plugins()
    cfg = EnvConfig.get_choice_class(env_type)(episode_length=40)
    assert cfg.type == env_type and cfg.fps == 15
    features = env_to_policy_features(cfg)
    assert features["observation.images.front"].shape == (3, 128, 128) and features["action"].shape == (8,)
    vec = make_env(cfg, n_envs=1)[env_type][0]
    try:
        obs, info = vec.reset(seed=[77])
        ref = prowam_env.MultiStepEnv(prowam_env.MultiStepConfig(task=task))
        ref_obs, _ = ref.reset(seed=77)
        assert np.array_equal(obs["pixels"]["front"][0], ref_obs["observation.images.front"])
        assert vec.call("task")[0] == ref.task and vec.call("_max_episode_steps")[0] == 40
        inner = vec.envs[0].unwrapped.unwrapped_env
        assert isinstance(inner, prowam_env.MultiStepEnv) and inner.config.task == task
    finally:
        vec.close()
