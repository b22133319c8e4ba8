"""Small HDF5 episode files in the layouts of ACT / ALOHA and robomimic / LIBERO, written with h5py.

Imported by tests as ``hdf5_episodes``. The layouts follow the recorders: ACT's
``record_sim_episodes.py`` (``/observations/qpos``, ``/observations/qvel``,
``/observations/images/<cam>``, ``/action``, root attribute ``sim``), ALOHA's
``record_episodes.py`` with compression (images JPEG-encoded by ``cv2.imencode`` and
zero-padded to the longest, ``/compress_len`` of shape (cameras, T), root attribute
``compress``), robomimic's ``data/demo_K/{obs/<key>, actions, rewards, dones}``,
``data.attrs["env_args"]`` JSON and ``mask/<name>``, and LIBERO's
``data.attrs["problem_info"]`` JSON. Every array is returned so tests can compare.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np

ACT_CAMS = ("left_wrist", "top")
ROBOMIMIC_TASK = "put the black bowl on the plate"
HEIGHT, WIDTH = 24, 32


def image(k: int, seed: int = 0) -> np.ndarray:
    """A smooth RGB picture that changes with ``k`` (video codecs keep it above 30 dB)."""
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    img = np.stack(
        [
            128 + 60 * np.sin(x / 7 + k / 4 + seed),
            128 + 60 * np.cos(y / 6 + k / 5),
            100 + 30 * np.sin((x + y) / 9 + seed),
        ],
        axis=-1,
    )
    return np.round(img).astype(np.uint8)  # (H, W, 3)


def write_act(path: Path, steps: int = 12, compress: bool = False, seed: int = 0) -> dict[str, np.ndarray]:
    """One ACT / ALOHA episode file; returns its arrays (images as decoded back, for ``compress``)."""
    rng = np.random.default_rng(seed)
    arrays: dict[str, np.ndarray] = {
        "/observations/qpos": rng.normal(size=(steps, 14)),
        "/observations/qvel": rng.normal(size=(steps, 14)),
        "/action": rng.normal(size=(steps, 14)),
    }
    for c, cam in enumerate(ACT_CAMS):
        arrays[f"/observations/images/{cam}"] = np.stack([image(k, c) for k in range(steps)])
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as root:
        root.attrs["sim"] = True
        obs = root.create_group("observations")
        images = obs.create_group("images")
        if compress:
            root.attrs["compress"] = True
            encoded = {
                cam: [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].reshape(-1) for im in arrays[name]]
                for cam in ACT_CAMS
                for name in [f"/observations/images/{cam}"]
            }
            lengths = np.array([[len(b) for b in encoded[cam]] for cam in ACT_CAMS])  # (cameras, T)
            padded = int(lengths.max())
            for cam in ACT_CAMS:
                rows = np.zeros((steps, padded), np.uint8)
                for k, buf in enumerate(encoded[cam]):
                    rows[k, : len(buf)] = buf
                images.create_dataset(cam, data=rows, chunks=(1, padded))
                # what ACT's loader reads back: cv2.imdecode of each padded row
                arrays[f"/observations/images/{cam}"] = np.stack([cv2.imdecode(r, 1) for r in rows])
            root.create_dataset("compress_len", data=lengths.astype(np.float64))
        else:
            for cam in ACT_CAMS:
                images.create_dataset(cam, data=arrays[f"/observations/images/{cam}"], chunks=(1, HEIGHT, WIDTH, 3))
        obs.create_dataset("qpos", data=arrays["/observations/qpos"])
        obs.create_dataset("qvel", data=arrays["/observations/qvel"])
        root.create_dataset("action", data=arrays["/action"])
    return arrays


def write_robomimic(
    path: Path,
    lengths: tuple[int, ...] = (9, 11, 10),
    train: tuple[int, ...] = (0, 2),
    control_freq: int = 20,
    libero: bool = True,
    success: tuple[bool, ...] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """One robomimic / LIBERO file with ``len(lengths)`` demos; returns demo -> its arrays.

    Images are stored upside down, as robomimic and LIBERO store them; the arrays returned
    under ``obs/agentview_rgb`` are the upright pictures.
    """
    rng = np.random.default_rng(1)
    demos: dict[str, dict[str, np.ndarray]] = {}
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_kwargs = {"robots": ["Panda"], "control_freq": control_freq, "camera_heights": HEIGHT}
        data.attrs["env_args"] = json.dumps({"env_name": "LIBERO_Kitchen", "type": 1, "env_kwargs": env_kwargs})
        if libero:
            info = {"problem_name": "libero_kitchen", "domain_name": "kitchen", "language_instruction": ROBOMIMIC_TASK}
            data.attrs["problem_info"] = json.dumps(info)
            data.attrs["bddl_file_name"] = "put_the_black_bowl_on_the_plate.bddl"
        data.attrs["total"] = int(sum(lengths))
        for d, steps in enumerate(lengths):
            name = f"demo_{d}"
            upright = np.stack([image(k, d) for k in range(steps)])
            arrays = {
                "obs/joint_states": rng.normal(size=(steps, 7)),
                "obs/gripper_states": rng.uniform(0, 0.04, size=(steps, 2)),
                "obs/agentview_rgb": upright,
                "actions": rng.uniform(-1, 1, size=(steps, 7)),
            }
            demos[name] = arrays
            g = data.create_group(name)
            g.attrs["num_samples"] = steps
            g.attrs["model_file"] = "<mujoco/>"
            if success is not None:
                g.attrs["success"] = success[d]
            obs = g.create_group("obs")
            obs.create_dataset("joint_states", data=arrays["obs/joint_states"])
            obs.create_dataset("gripper_states", data=arrays["obs/gripper_states"])
            obs.create_dataset("agentview_rgb", data=upright[:, ::-1], compression="gzip", chunks=(2, HEIGHT, WIDTH, 3))
            wrist = np.stack([image(k, d + 5) for k in range(steps)])[:, ::-1]
            obs.create_dataset("eye_in_hand_rgb", data=wrist, compression="gzip", chunks=(2, HEIGHT, WIDTH, 3))
            g.create_dataset("actions", data=arrays["actions"])
            g.create_dataset("rewards", data=np.zeros(steps))
            g.create_dataset("dones", data=np.eye(1, steps, steps - 1, dtype=np.uint8).reshape(-1))
            g.create_dataset("states", data=rng.normal(size=(steps, 5)))
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array([f"demo_{d}".encode() for d in train]))
        mask.create_dataset(
            "valid", data=np.array([f"demo_{d}".encode() for d in range(len(lengths)) if d not in train])
        )
    return demos


ACT_MAPPING = """
[dataset]
fps = 50
robot_type = "aloha"
[hdf5]
rate_hz = 50
[task]
source = "fixed"
text = "transfer the cube"
[features."observation.state"]
dataset = "/observations/qpos"
[features."observation.velocity"]
dataset = "/observations/qvel"
[features.action]
dataset = "/action"
[features."observation.images.left_wrist"]
dataset = "/observations/images/left_wrist"
[features."observation.images.top"]
dataset = "/observations/images/top"
"""

ROBOMIMIC_MAPPING = """
[dataset]
fps = 20
[hdf5]
mask = "train"
[task]
source = "attribute"
key = "problem_info.language_instruction"
[features."observation.state"]
sources = [
  { dataset = "obs/joint_states", names = ["j1", "j2", "j3", "j4", "j5", "j6", "j7"] },
  { dataset = "obs/gripper_states", names = ["finger_l", "finger_r"] },
]
interpolation = "linear"
[features.action]
dataset = "actions"
[features."observation.images.agentview"]
dataset = "obs/agentview_rgb"
flip = "vertical"
"""
