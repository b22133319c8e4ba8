"""Ingest speed and memory: the sample data and a generated large ROS1 bag.

Prints frames/s, MB/s and peak RSS of ``prowam ingest`` and, for the large bag, the
ratio of ingest time to a plain rosbags read-and-deserialize of every message of
the same bag (the floor any ROS-bag converter pays).

    .venv/bin/python bench/bench_ingest.py                 # sample + large bag (about 2-4 min)
    .venv/bin/python bench/bench_ingest.py --seconds 60    # a smaller large bag
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from _common import JOINTS, frames_of, mapping_text, rosbags_floor

from prowam_data.readers.logwriter import LogMessage, f64_array, header, write_log

REPO = Path(__file__).resolve().parents[1]

TYPES = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/joint_command": "std_msgs/msg/Float64MultiArray",
    "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/instruction": "std_msgs/msg/String",
}


def large_bag(path: Path, seconds: int, js_hz: int, cam_hz: int, width: int, height: int) -> None:
    """A bag with ``seconds * js_hz`` JointStates and ``seconds * cam_hz`` 320x240 JPEGs."""
    t0 = 1_700_000_000 * 10**9
    msgs: list[LogMessage] = []
    for k in range(seconds * js_hz):
        t = t0 + k * 10**9 // js_hz
        q = np.sin(np.arange(9) + t / 1e9)
        msgs.append(
            LogMessage(
                t + 500_000,
                "/joint_states",
                {"header": header(t), "name": JOINTS, "position": q.tolist(), "velocity": [], "effort": []},
                k,
            )
        )
        if k % (js_hz // 100) == 0:
            msgs.append(LogMessage(t + 300_000, "/joint_command", f64_array(q[:7]), k))
    yy, xx = np.mgrid[0:height, 0:width]
    for k in range(seconds * cam_hz):
        t = t0 + k * 10**9 // cam_hz
        img = np.stack([(xx + 3 * k) % 256, (yy + k) % 256, ((xx + yy) // 2 + 5 * k) % 256], axis=-1).astype(np.uint8)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        msgs.append(
            LogMessage(
                t + 30_000_000,
                "/camera/image/compressed",
                {"header": header(t, "cam"), "format": "jpeg", "data": jpeg.tobytes()},
                k,
            )
        )
    for k in range(seconds):
        msgs.append(LogMessage(t0 + k * 10**9, "/instruction", {"data": "move the arm around"}, k))
    msgs.sort(key=lambda m: m.t_ns)
    write_log(path, "ros1", TYPES, msgs)


def run_ingest(sources: list[Path], mapping: Path, out: Path) -> tuple[float, int]:
    """(wall seconds, peak RSS in MB of the ingest process) of one ``prowam ingest``."""
    prowam = Path(sys.executable).parent / "prowam"
    cmd = [str(prowam), "ingest", *map(str, sources), "--mapping", str(mapping), "--out", str(out), "--no-progress"]
    probe = (
        "import resource, subprocess, sys, time\n"
        "t = time.perf_counter(); r = subprocess.run(sys.argv[1:]); dt = time.perf_counter() - t\n"
        "print(dt, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode)\n"
    )
    res = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True, check=True)
    dt, rss_kb, rc = res.stdout.split()[-3:]
    if rc != "0":
        raise SystemExit(f"ingest failed ({rc}): {res.stderr.strip()}")
    return float(dt), int(rss_kb) // 1024


def size_mb(paths: list[Path]) -> float:
    total = 0
    for p in paths:
        total += sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size
    return total / 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=int, default=200, help="length of the large bag (default 200: 100k JointStates)")
    ap.add_argument("--js-hz", type=int, default=500)
    ap.add_argument("--cam-hz", type=int, default=15)
    ap.add_argument("--skip-sample", action="store_true")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {platform.python_version()}, cpus={__import__('os').cpu_count()}")
    with tempfile.TemporaryDirectory(prefix="prowam-bench-") as tmp_s:
        tmp = Path(tmp_s)
        if not args.skip_sample:
            src = [REPO / "sample_data" / "mcap"]
            dt, rss = run_ingest(src, REPO / "sample_data" / "mapping.toml", tmp / "sample")
            n = frames_of(tmp / "sample")
            mb = size_mb(src)
            print(
                f"sample (10 MCAP episodes, {mb:.1f} MB): {n} frames in {dt:.2f} s = {n / dt:.0f} frames/s, "
                f"{mb / dt:.2f} MB/s, peak RSS {rss} MB (process start and LeRobot import included)"
            )
        bag = tmp / "large.bag"
        t = time.perf_counter()
        large_bag(bag, args.seconds, args.js_hz, args.cam_hz, 320, 240)
        mb = size_mb([bag])
        print(
            f"large bag: {args.seconds * args.js_hz} JointState + {args.seconds * args.cam_hz} images 320x240, "
            f"{mb:.1f} MB (written in {time.perf_counter() - t:.1f} s)"
        )
        floor_s, n_msgs = rosbags_floor(bag)
        print(f"rosbags read + deserialize: {n_msgs} messages in {floor_s:.2f} s = {n_msgs / floor_s:.0f} msg/s")
        mapping = tmp / "mapping.toml"
        mapping.write_text(mapping_text())
        dt, rss = run_ingest([bag], mapping, tmp / "large")
        n = frames_of(tmp / "large")
        print(
            f"ingest large bag: {n} frames in {dt:.2f} s = {n / dt:.0f} frames/s, {mb / dt:.2f} MB/s, peak RSS {rss} MB"
        )
        print(f"ratio ingest / rosbags read+deserialize: {dt / floor_s:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
