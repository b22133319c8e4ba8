"""End-effector action chunks: FK of the recorded joint targets, IK back, and a run that trains and acts with them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from wam_helpers import TINY_W

from prowam_cli.main import main
from prowam_data.constants import ACTION, EE_POS, OBS_STATE
from prowam_data.dataset import Dataset
from prowam_env import PickPlaceEnv
from prowam_model.episodes import DataError
from prowam_model.wam.data import ee_action_space
from prowam_model.wam.ee_actions import target_placement
from prowam_model.wam.policy import ProWAMPolicy
from prowam_model.wam.train import WAMTrainConfig, train_wam


def columns(root: Path, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    table = Dataset(root).lerobot().hf_dataset.with_format(None)
    take = [np.asarray(table[k][:rows], dtype=np.float64) for k in (ACTION, OBS_STATE, EE_POS)]
    return take[0], take[1], take[2]


def test_fk_then_ik_reaches_the_recorded_targets(stage1: tuple[Path, Path]) -> None:
    root, _ = stage1
    space = ee_action_space(Dataset(root))
    action, state, ee_pos = columns(root, 120)
    ee = space.to_ee(action)  # (T, 3 + 6 + 1)
    assert ee.shape == (120, 10)
    np.testing.assert_allclose(ee[:, 9], action[:, 7])  # the gripper width passes through
    np.testing.assert_allclose(space.ee_position(state), ee_pos, atol=1e-6)  # = label-gates' FK of the state
    joints = space.to_joint(ee[40:56], state[40])  # one chunk, from the measured state at its first step
    np.testing.assert_allclose(space.to_ee(joints)[:, :3], ee[40:56, :3], atol=1e-4)  # within 0.1 mm
    np.testing.assert_allclose(joints[:, 7], action[40:56, 7], atol=1e-6)


def test_a_rotation_off_orthonormal_is_projected_back() -> None:
    R = pin.rpy.rpyToMatrix(0.3, -0.2, 1.1)
    noisy = np.concatenate([R[:, 0] * 1.3, R[:, 1] + 0.05 * R[:, 0]])
    M = target_placement(np.array([0.1, 0.2, 0.3]), noisy)
    np.testing.assert_allclose(M.rotation, R, atol=1e-9)


def test_a_dataset_without_gate_labels_has_no_robot(sample_dataset: Path) -> None:
    with pytest.raises(DataError, match="needs the robot of `prowam label-gates`"):
        ee_action_space(Dataset(sample_dataset))


def test_a_run_with_ee_chunks_acts_in_joint_targets(
    stage1: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    root, progress = stage1
    run = root.parent / "wam_ee"
    cfg = dataclasses.replace(TINY_W, action_space="ee")
    train_wam(root, run, progress, cfg, WAMTrainConfig(steps=4, batch_size=4, warmup_steps=0, log_every=1))
    config = json.loads((run / "config.json").read_text())
    assert config["ee_actions"]["robot"] == "panda" and len(config["action_norm"]["mean"]) == 10
    assert len(config["state_norm"]["mean"]) == 9 + 3  # the end effector's position appended
    policy = ProWAMPolicy.from_run(run)
    env = PickPlaceEnv()
    obs, info = env.reset(seed=1000)
    chunk = policy.act(obs, info["task"])
    assert chunk.shape[1] == 8 and np.isfinite(chunk).all()  # 7 joint targets + the gripper, as the env takes
    lower, upper = policy.ee.robot.model.lowerPositionLimit[:7], policy.ee.robot.model.upperPositionLimit[:7]
    assert ((chunk[:, :7] >= lower - 1e-9) & (chunk[:, :7] <= upper + 1e-9)).all()
    env.step(chunk[0])
    env.close()
    # LeRobot's policy has no IK: exporting the run is refused with the reason, not a traceback
    assert main(["export", str(run), "--out", str(root.parent / "wam_ee_export")]) != 0
    assert "rolled out by `prowam eval --env` only" in capsys.readouterr().err


@pytest.mark.parametrize("source", ["stateless", "time_only"])
def test_stand_in_progress_reads_the_datasets_previous_action_beside_ee_chunks(
    stage1: tuple[Path, Path], source: str
) -> None:
    """a_{t-1} is the dataset's (8 joint targets) while the chunks are 10-d end-effector targets."""
    root, progress = stage1
    run = root.parent / f"wam_ee_{source}"
    cfg = dataclasses.replace(TINY_W, action_space="ee", progress_source=source)
    train_wam(root, run, progress, cfg, WAMTrainConfig(steps=2, batch_size=4, warmup_steps=0, log_every=1))
    policy = ProWAMPolicy.from_run(run)
    env = PickPlaceEnv()
    obs, info = env.reset(seed=1000)
    for _ in range(2):  # the second tick feeds the executed action back as a_{t-1}
        chunk = policy.act(obs, info["task"])
        obs, *_ = env.step(chunk[0])
    env.close()
    assert chunk.shape[1] == 8 and np.isfinite(chunk).all()
