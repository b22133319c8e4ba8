"""FK throughput: ``ee_positions`` against a bare Pinocchio loop on random Panda configurations.

Prints configurations/s of both, their ratio and the machine. A figure printer, not a test.

    .venv/bin/python bench/bench_fk.py             # 100k configurations
    .venv/bin/python bench/bench_fk.py --n 20000
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin
from _common import cpu_model

from prowam_data.kinematics import Robot, ee_positions, load_robot

REPO = Path(__file__).resolve().parents[1]


def bare_loop(robot: Robot, qs: np.ndarray) -> np.ndarray:
    """The reference: framesForwardKinematics per configuration, read the one frame."""
    model, data, fid = robot.model, robot.model.createData(), robot.ee_frame_id
    out = np.empty((len(qs), 3))
    for i, q in enumerate(qs):
        pin.framesForwardKinematics(model, data, q)
        out[i] = data.oMf[fid].translation
    return out


def best_rate(fn: Callable[[], np.ndarray], n: int, repeats: int) -> tuple[float, np.ndarray]:
    """Best configurations/s over ``repeats`` runs of ``fn()``."""
    best, result = float("inf"), np.empty(0)
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return n / best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="random configurations")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each; the best is reported")
    args = parser.parse_args()

    robot = load_robot("panda")
    rng = np.random.default_rng(0)
    qs = rng.uniform(robot.model.lowerPositionLimit, robot.model.upperPositionLimit, (args.n, robot.nq))

    bare_rate, bare = best_rate(lambda: bare_loop(robot, qs), args.n, args.repeats)
    ours_rate, ours = best_rate(lambda: ee_positions(robot, qs), args.n, args.repeats)
    assert np.allclose(ours, bare, atol=1e-12), np.abs(ours - bare).max()

    print(f"machine: {platform.system()} {platform.machine()}, {cpu_model()}, {os.cpu_count()} CPUs")
    print(f"python {platform.python_version()}, pinocchio {pin.__version__}, numpy {np.__version__}")
    print(f"panda '{robot.ee_frame}', {args.n} random configurations, best of {args.repeats}")
    print(f"bare pinocchio loop (framesForwardKinematics): {bare_rate:12,.0f} configurations/s")
    print(f"ee_positions (forwardKinematics + 1 frame):    {ours_rate:12,.0f} configurations/s")
    print(f"ratio ee_positions / bare loop: {ours_rate / bare_rate:.2f}x")


if __name__ == "__main__":
    main()
