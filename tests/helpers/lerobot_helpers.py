"""Opening datasets in tests the way users do (imported as ``lerobot_helpers``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def load(root: Path):  # noqa: ANN201 - LeRobotDataset
    """``LeRobotDataset`` of a local dataset, decoding video with PyAV."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")


def column(table, key: str) -> np.ndarray:  # noqa: ANN001 - datasets.Dataset
    """A feature column as (N, D) (LeRobot stores one-value features as scalars)."""
    values = np.array(table[key], dtype=np.float64)
    return values.reshape(len(values), -1)


def lerobot_eval(policy: Path, out: Path, episodes: int = 1, episode_length: int = 12) -> dict:
    """``lerobot-eval`` of a ``pretrained_model`` folder on ``--env.type=prowam_pickplace`` (no plugin
    flag: LeRobot finds both plugins itself); its ``eval_info.json``."""
    import json
    import os
    import subprocess
    import sys

    cmd = [
        str(Path(sys.executable).with_name("lerobot-eval")),
        f"--policy.path={policy}",
        "--policy.device=cpu",
        "--env.type=prowam_pickplace",
        f"--env.episode_length={episode_length}",
        f"--eval.n_episodes={episodes}",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())
