"""label-gates and label-prefix speed on a 100-episode dataset, and FK against Pinocchio's own loop.

Builds a LeRobot dataset (no video) of ``--episodes`` episodes from the sample's joint
trajectories (each episode is one sample episode, slightly perturbed), then times
``label_gates`` (no plots) and ``label_prefix`` end to end (read, FK, labels, write
through LeRobot's modify_features), and the FK part alone against a bare Pinocchio
loop over the same configurations. Then ``label_gates`` with the PNG timelines
(the CLI's default) and ``--workers`` 1 and 2 on copies of the dataset, checking that
both write the same files. Prints the figures; a figure printer, not a test.

    .venv/bin/python bench/bench_labels.py                # 100 episodes
    .venv/bin/python bench/bench_labels.py --episodes 300 --workers 4
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# ruff: noqa: E402 (the environment and LeRobot's log level are set before tqdm and LeRobot are imported)
os.environ.setdefault("TQDM_DISABLE", "1")
logging.getLogger("lerobot").setLevel(logging.ERROR)  # torchcodec fallback notices

import numpy as np
from _common import cpu_model
from bench_fk import bare_loop

from prowam_data.kinematics import ee_positions, load_robot
from prowam_data.labels import label_gates, label_prefix, load_label_config
from prowam_data.readers import ArrayRecord, JointStateRecord, open_log
from prowam_data.sync import Stream, resample
from prowam_model.text import load_tokenizer

REPO = Path(__file__).resolve().parents[1]

FPS = 15
LABELS = REPO / "sample_data" / "labels.toml"
JOINTS = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]


def sample_episodes() -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(state (T, 9), gripper (T, 1), task) of each sample episode, resampled to FPS."""
    out = []
    for bag in sorted((REPO / "sample_data" / "ros1").glob("*.bag")):
        with open_log(bag) as reader:
            recs = list(reader.messages(["/joint_states", "/gripper/command", "/instruction"]))
        js = [r for r in recs if isinstance(r, JointStateRecord)]
        gr = [r for r in recs if isinstance(r, ArrayRecord)]
        task = next(r.text for r in recs if r.topic == "/instruction")
        streams = [
            Stream(
                "s",
                "/joint_states",
                np.array([r.header_t_ns for r in js]),
                np.stack([r.position for r in js]),
                "linear",
                10**8,
            ),
            Stream(
                "g",
                "/gripper/command",
                np.array([r.t_ns for r in gr]),
                np.stack([r.values for r in gr]),
                "hold",
                3 * 10**8,
            ),
        ]
        _, (s, g), _ = resample(streams, FPS)
        out.append((s.values.astype(np.float32), g.values.astype(np.float32), task))
    return out


def build_dataset(root: Path, episodes: int, base: list[tuple[np.ndarray, np.ndarray, str]]) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (9,), "names": JOINTS},
        "observation.gripper": {"dtype": "float32", "shape": (1,), "names": ["width"]},
    }
    ds = LeRobotDataset.create("bench/labels", fps=FPS, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(0)
    frames = 0
    for k in range(episodes):
        state, gripper, task = base[k % len(base)]
        state = state + rng.normal(0, 1e-3, state.shape).astype(np.float32)
        for s, g in zip(state, gripper, strict=True):
            ds.add_frame({"observation.state": s, "observation.gripper": g, "task": task})
        ds.save_episode()
        frames += len(state)
    ds.finalize()
    return frames


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def workers_run(src: Path, tmp: Path, workers: int) -> tuple[float, dict[str, str]]:
    """Seconds of ``prowam label-gates --workers N`` (with timelines) on a copy of ``src``, and what it wrote."""
    root = tmp / f"w{workers}" / "ds"
    shutil.copytree(src, root)
    cmd = [str(Path(sys.executable).parent / "prowam"), "label-gates", str(root), "--config", str(LABELS)]
    t = time.perf_counter()
    subprocess.run(
        [*cmd, "--plots", str(root.parent / "plots"), "--workers", str(workers)], check=True, stdout=subprocess.DEVNULL
    )
    dt = time.perf_counter() - t
    return dt, {**tree_digest(root), **{f"plots/{k}": v for k, v in tree_digest(root.parent / "plots").items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2, help="compared with 1 (default 2)")
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="prowam-bench-labels-") as tmp:
        root = Path(tmp) / "ds"
        t = time.perf_counter()
        base = sample_episodes()
        frames = build_dataset(root, args.episodes, base)
        print(f"dataset: {args.episodes} episodes, {frames} frames (built in {time.perf_counter() - t:.1f} s)")
        cfg = load_label_config(REPO / "sample_data" / "labels.toml")
        t = time.perf_counter()
        report = label_gates(root, cfg, plots_dir=None)
        dt = time.perf_counter() - t
        print(
            f"label-gates: {len(report.episodes)} episodes, {frames} frames in {dt:.2f} s = {frames / dt:,.0f} frames/s"
            " (read + FK + labels + write through LeRobot)"
        )
        t = time.perf_counter()
        tok = load_tokenizer()
        label_prefix(root, tok.tokens, {"name": tok.info.name})
        dt = time.perf_counter() - t
        print(f"label-prefix: {frames} frames in {dt:.2f} s = {frames / dt:,.0f} frames/s")
        # the FK part alone, on the dataset's own configurations
        robot = load_robot("panda")
        states = np.concatenate([s for s, _, _ in base] * max(1, args.episodes // len(base)))
        qs = robot.q_from_state(states.astype(np.float64), robot.q_index(JOINTS))
        t = time.perf_counter()
        ours = ee_positions(robot, qs)
        ours_rate = len(qs) / (time.perf_counter() - t)
        t = time.perf_counter()
        bare = bare_loop(robot, qs)
        bare_rate = len(qs) / (time.perf_counter() - t)
        assert np.allclose(ours, bare, atol=1e-12)
        print(
            f"FK: ee_positions {ours_rate:,.0f} configurations/s, bare pinocchio loop {bare_rate:,.0f} "
            f"configurations/s ({ours_rate / bare_rate:.2f}x), {len(qs)} configurations"
        )
        clean = Path(tmp) / "clean"
        build_dataset(clean, args.episodes, base)
        t1, d1 = workers_run(clean, Path(tmp), 1)
        tn, dn = workers_run(clean, Path(tmp), args.workers)
        print(
            f"prowam label-gates with timelines (process start included): "
            f"--workers 1 {t1:.2f} s ({frames / t1:,.0f} frames/s), "
            f"--workers {args.workers} {tn:.2f} s ({frames / tn:,.0f} frames/s): {t1 / tn:.2f}x "
            f"(limit {min(args.workers, os.cpu_count() or 1)} cores); "
            f"{'same' if d1 == dn else 'DIFFERENT'} {len(d1)} files"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
