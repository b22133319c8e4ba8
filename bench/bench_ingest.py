"""Ingest speed and memory: the sample data and a generated large ROS1 bag.

Prints frames/s, MB/s and peak RSS of ``prowam ingest`` and, for the large bag, the
ratio of ingest time to a plain rosbags read-and-deserialize of every message of
the same bag (the floor any ROS-bag converter pays).

    .venv/bin/python bench/bench_ingest.py                 # sample + large bag (about 2-4 min)
    .venv/bin/python bench/bench_ingest.py --seconds 60    # a smaller large bag
    .venv/bin/python bench/bench_ingest.py --throughput    # floors vs prowam: 1 and 10 bags of 60 s (~8 min)

``--throughput`` writes ``--bags`` bags of ``--bag-seconds`` (JPEG 320x240 at 15 Hz, 9-joint
JointState at 100 Hz) and measures, in the same run: the floors of each bag (rosbags read +
deserialize, cv2 JPEG decode, PyAV encode with LeRobot's codec settings), the start of a
process that ingests (interpreter, prowam's and LeRobot's imports, split by package from
``python -X importtime``), and ``prowam ingest`` of one bag and of all of them in one command,
each against 1.5 x (its summed floors + one process start).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SVT_LOG", "1")  # the encoder floor below: SVT-AV1 prints its whole config otherwise

import cv2  # noqa: E402
import numpy as np
from _common import JOINTS, frames_of, mapping_text, prowam, rosbags_floor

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


def import_split() -> dict[str, float]:
    """Seconds of import (self time, ``-X importtime``) of ``prowam ingest``'s modules by top-level package."""
    code = "import prowam_cli.ingest, prowam_data.export.ingest, lerobot.datasets.lerobot_dataset"
    res = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True, check=True)
    by: dict[str, float] = {}
    for line in res.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line or "self [us]" in line:
            continue
        self_us, _, name = line.removeprefix("import time:").split("|")
        top = name.strip().split(".")[0]
        by[top] = by.get(top, 0.0) + int(self_us) / 1e6
    return by


def throughput(tmp: Path, bags: int, seconds: float) -> None:
    from bench_ingest_scale import encode_alone, measure, speed_episode
    from rosbags.highlevel import AnyReader

    logs = tmp / "logs"
    paths = [speed_episode(logs / f"ep{i:02d}.bag", "ros1", seconds, seed=i) for i in range(bags)]
    mapping = tmp / "mapping.toml"
    mapping.write_text(mapping_text("/camera/image/compressed"))
    floors = []
    for i, path in enumerate(paths):
        read_s, _ = rosbags_floor(path)
        jpegs = []
        with AnyReader([path]) as reader:
            conns = [c for c in reader.connections if c.topic == "/camera/image/compressed"]
            for conn, _, raw in reader.messages(connections=conns):
                jpegs.append(reader.deserialize(raw, conn.msgtype).data)
        t = time.perf_counter()
        frames = [cv2.cvtColor(cv2.imdecode(np.asarray(j), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for j in jpegs]
        decode_s = time.perf_counter() - t
        encode_s, _, _ = encode_alone(iter(frames), 15, tmp / f"alone{i}.mp4")
        floors.append(read_s + decode_s + encode_s)
        if i == 0:
            print(f"floors of one {seconds:.0f} s bag: read + deserialize {read_s:.2f} s, decode {decode_s:.2f} s, "
                  f"encode (LeRobot's settings) {encode_s:.2f} s = {floors[0]:.2f} s")  # fmt: skip
    start = measure([sys.executable, "-c", "import prowam_cli.ingest, prowam_data.export.ingest, "
                     "lerobot.datasets.lerobot_dataset"], sample_tree=False)  # fmt: skip
    split = import_split()
    ours = sum(v for k, v in split.items() if k.startswith("prowam"))
    lerobot = split.get("lerobot", 0.0)
    rest = sum(split.values()) - ours - lerobot
    print(f"process start with ingest's imports: {start.wall_s:.2f} s; import self time: prowam {ours:.2f} s, "
          f"LeRobot {lerobot:.2f} s, the rest (torch, datasets, av, ...) {rest:.2f} s")  # fmt: skip
    for label, srcs, floor in (("1 bag", paths[:1], floors[0]), (f"{bags} bags", paths, sum(floors))):
        out = tmp / f"out_{len(srcs)}"
        r = measure(prowam("ingest", *srcs, "--mapping", mapping, "--out", out, "--no-progress"), sample_tree=False)
        bound = 1.5 * (floor + start.wall_s)
        print(f"ingest {label:<8} in one command: {r.wall_s:6.1f} s wall, {r.cpu_s:.0f} CPU-s, "
              f"peak RSS {r.rss_max_mb} MB; "
              f"floors {floor:.1f} s + start {start.wall_s:.1f} s -> bound 1.5x = {bound:.1f} s: "
              f"{'within' if r.wall_s <= bound else 'OVER'} ({r.wall_s / (floor + start.wall_s):.2f}x)")  # fmt: skip
        shutil.rmtree(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=int, default=200, help="length of the large bag (default 200: 100k JointStates)")
    ap.add_argument("--js-hz", type=int, default=500)
    ap.add_argument("--cam-hz", type=int, default=15)
    ap.add_argument("--skip-sample", action="store_true")
    ap.add_argument("--throughput", action="store_true", help="only the floors-vs-prowam comparison (see above)")
    ap.add_argument("--bags", type=int, default=10)
    ap.add_argument("--bag-seconds", type=float, default=60.0)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {platform.python_version()}, cpus={__import__('os').cpu_count()}")
    if args.throughput:
        with tempfile.TemporaryDirectory(prefix="prowam-bench-") as tmp_s:
            throughput(Path(tmp_s), args.bags, args.bag_seconds)
        return 0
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
