"""Ingest at scale: the ``--workers`` speed-up against its limits, and the memory of a ~2 GB bag.

Part 1 writes ``--episodes`` generated logs (320x240 JPEG camera at 15 Hz, 9-joint
JointState at 100 Hz) and times ``prowam ingest`` with ``--workers 1`` and each other
count of ``--workers`` (default 2), and with datatrove's ``--executor local --tasks N``
(``--datatrove-tasks``, default 2; 0 skips it). It prints each speed-up next to its
limits: the CPU cores, and the video encoder alone (the same frames through PyAV with
LeRobot's codec settings, measured here), whose time divided by the usable cores is the
floor of any ingest.

Part 2 writes a ~``--big-gb`` GB bag, streaming (raw 640x480 rgb8 images at 30 Hz and
a 500 Hz JointState, never more than one message in memory), ingests it and prints
the peak RSS of the ingest against the 1.5 GB bound: the largest process (getrusage
of the children) and the sum over the process tree (sampled from /proc).

    .venv/bin/python bench/bench_ingest_scale.py                     # both parts, ~10 min on 2 cores
    .venv/bin/python bench/bench_ingest_scale.py --skip-big          # part 1 only
    .venv/bin/python bench/bench_ingest_scale.py --skip-speedup --big-format mcap --tmp /data/tmp
    python3 bench/bench_ingest_scale.py --skip-big --episodes 16 --seconds 10 --workers 4 8 16 --datatrove-tasks 16
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

os.environ.setdefault("SVT_LOG", "1")  # the encoder alone below: SVT-AV1 prints its whole config otherwise

import cv2  # noqa: E402
import numpy as np
from _common import JOINTS, cpu_model, frames_of, mapping_text, prowam, rosbags_floor

from prowam_data.readers.logwriter import LogMessage, f64_array, header, write_log

REPO = Path(__file__).resolve().parents[1]

RSS_BOUND_MB = 1536
T0 = 1_700_000_000 * 10**9


# ---------------------------------------------------------------- generated logs


def joint_messages(seconds: float, hz: int) -> Iterator[LogMessage]:
    for k in range(int(seconds * hz)):
        t = T0 + k * 10**9 // hz
        q = np.sin(np.arange(9) + t / 1e9)
        yield LogMessage(
            t + 500_000,
            "/joint_states",
            {"header": header(t), "name": JOINTS, "position": q.tolist(), "velocity": [], "effort": []},
            k,
        )
        if k % max(1, hz // 100) == 0:
            yield LogMessage(t + 300_000, "/joint_command", f64_array(q[:7]), k)


def camera_image(k: int, base: np.ndarray) -> np.ndarray:
    """Frame k: a fixed noise texture moving 3 px per frame over a moving gradient (hard to compress)."""
    h, w, _ = base.shape
    yy, xx = np.mgrid[0:h, 0:w]
    grad = ((xx + yy) // 4 + 5 * k) % 256
    return ((np.roll(base, 3 * k, axis=1).astype(np.uint16) + grad[..., None]) // 2).astype(np.uint8)


def merged(*streams: Iterator[LogMessage]) -> Iterator[LogMessage]:
    import heapq

    return heapq.merge(*streams, key=lambda m: m.t_ns)


def speed_episode(path: Path, fmt: str, seconds: float, seed: int) -> Path:
    """One episode of the speed-up set: JPEG 320x240 at 15 Hz, JointState at 100 Hz."""
    base = np.random.default_rng(seed).integers(0, 256, (240, 320, 3), dtype=np.uint8)

    def images() -> Iterator[LogMessage]:
        for k in range(int(seconds * 15)):
            t = T0 + k * 10**9 // 15
            ok, jpeg = cv2.imencode(".jpg", camera_image(k, base), [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            msg = {"header": header(t, "cam"), "format": "jpeg", "data": jpeg.tobytes()}
            yield LogMessage(t + 30_000_000, "/camera/image/compressed", msg, k)

    task = iter([LogMessage(T0, "/instruction", {"data": f"move the arm around ({seed % 3})"}, 0)])
    types = {
        "/joint_states": "sensor_msgs/msg/JointState",
        "/joint_command": "std_msgs/msg/Float64MultiArray",
        "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
        "/instruction": "std_msgs/msg/String",
    }
    return write_log(path, fmt, types, merged(joint_messages(seconds, 100), images(), task))


def big_log(path: Path, fmt: str, target_bytes: int) -> tuple[Path, int]:
    """Raw 640x480 rgb8 images at 30 Hz (921,600 bytes each) until ``target_bytes``; JointState at 500 Hz."""
    h, w = 480, 640
    n_images = max(2, target_bytes // (h * w * 3))
    seconds = n_images / 30
    base = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)

    def images() -> Iterator[LogMessage]:
        for k in range(n_images):
            t = T0 + k * 10**9 // 30
            img = np.roll(base, 4 * k, axis=1)
            msg = {
                "header": header(t, "cam"),
                "height": h,
                "width": w,
                "encoding": "rgb8",
                "is_bigendian": 0,
                "step": 3 * w,
                "data": img.tobytes(),
            }
            yield LogMessage(t + 20_000_000, "/camera/image_raw", msg, k)

    task = iter([LogMessage(T0, "/instruction", {"data": "move the arm around"}, 0)])
    types = {
        "/joint_states": "sensor_msgs/msg/JointState",
        "/joint_command": "std_msgs/msg/Float64MultiArray",
        "/camera/image_raw": "sensor_msgs/msg/Image",
        "/instruction": "std_msgs/msg/String",
    }
    return write_log(path, fmt, types, merged(joint_messages(seconds, 500), images(), task)), n_images


# ---------------------------------------------------------------- measuring


@dataclass
class Run:
    wall_s: float
    cpu_s: float  # user + sys of the whole process tree
    rss_max_mb: int  # largest single process (getrusage of the children)
    rss_tree_mb: int  # largest sum of RSS over the process tree (sampled; shared pages count once per process)
    pss_tree_mb: int  # largest sum of PSS over the process tree (sampled; shared pages split between them)


_PROBE = (
    "import resource, subprocess, sys, time\n"
    "t = time.perf_counter(); r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
    "dt = time.perf_counter() - t; u = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "print(dt, u.ru_utime + u.ru_stime, u.ru_maxrss, r.returncode)\n"
)


def _pss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _tree_kb(root_pid: int) -> tuple[int, int]:
    """Sums of VmRSS and of PSS over ``root_pid`` and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            status = (d / "status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        pid, ppid = int(d.name), int(fields.get("PPid", "0").strip())
        children.setdefault(ppid, []).append(pid)
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0]) if "VmRSS" in fields else 0
    total, pss, todo = 0, 0, [root_pid]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        pss += _pss_kb(pid)
        todo += children.get(pid, [])
    return total, pss


def measure(cmd: list[str], sample_tree: bool = True) -> Run:
    """Run ``cmd`` under a probe process; wall time, CPU time and peak RSS of everything it starts.

    ``sample_tree`` also samples the summed RSS and PSS of the process tree every 50 ms (what
    ``--workers N`` share); that walk of /proc costs up to half a core of a 2-core machine and
    holds the measured processes' memory-map locks, so timings that need no PSS turn it off
    (``Run.rss_tree_mb`` and ``pss_tree_mb`` are 0 then; ``rss_max_mb`` comes from the kernel)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _PROBE, *cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    peak = [0, 0]

    def sample() -> None:
        while proc.poll() is None:
            rss, pss = _tree_kb(proc.pid)
            peak[0], peak[1] = max(peak[0], rss), max(peak[1], pss)
            time.sleep(0.05)

    sampler = threading.Thread(target=sample, daemon=True)
    if sample_tree:
        sampler.start()
    out, err = proc.communicate()
    if sample_tree:
        sampler.join()
    dt, cpu, rss_kb, rc = out.split()[-4:]
    if rc != "0" or proc.returncode != 0:
        raise SystemExit(f"failed ({rc}): {' '.join(cmd)}\n{err[-3000:]}")
    return Run(float(dt), float(cpu), int(rss_kb) // 1024, peak[0] // 1024, peak[1] // 1024)


def encode_alone(frames: Iterator[np.ndarray], fps: int, out: Path) -> tuple[float, float, int]:
    """(wall s, CPU s, frames) to encode ``frames`` with PyAV and LeRobot's codec settings, nothing else."""
    import av
    from lerobot.configs.video import RGBEncoderConfig

    from prowam_data.mapping.config import VideoSpec

    spec = VideoSpec()
    cfg = RGBEncoderConfig(vcodec=spec.vcodec, crf=spec.crf, g=spec.g)
    wall = cpu = 0.0
    n = 0
    with av.open(str(out), "w") as container:
        stream = None
        for img in frames:
            t, c = time.perf_counter(), time.process_time()
            if stream is None:
                stream = container.add_stream(cfg.vcodec, fps, options=cfg.get_codec_options(None, as_strings=True))
                stream.pix_fmt, stream.width, stream.height = cfg.pix_fmt, img.shape[1], img.shape[0]
                stream.time_base = Fraction(1, fps)
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts = n
            for packet in stream.encode(frame):
                container.mux(packet)
            n += 1
            wall, cpu = wall + time.perf_counter() - t, cpu + time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        for packet in stream.encode() if stream is not None else []:
            container.mux(packet)
        wall, cpu = wall + time.perf_counter() - t, cpu + time.process_time() - c
    return wall, cpu, n


# ---------------------------------------------------------------- the two parts


def speedup(tmp: Path, episodes: int, seconds: float, workers: list[int], datatrove_tasks: int) -> None:
    cores = os.cpu_count() or 1
    logs = tmp / "logs"
    t = time.perf_counter()
    for i in range(episodes):
        speed_episode(logs / f"ep{i:02d}.bag", "ros1", seconds, seed=i)
    mapping = tmp / "mapping.toml"
    mapping.write_text(mapping_text("/camera/image/compressed"))
    print(
        f"speed-up set: {episodes} ROS1 episodes of {seconds:.0f} s (JPEG 320x240 at 15 Hz, JointState 100 Hz), "
        f"written in {time.perf_counter() - t:.1f} s"
    )

    def frames() -> Iterator[np.ndarray]:  # what the encoder gets: the decoded JPEGs, in order
        for i in range(episodes):
            base = np.random.default_rng(i).integers(0, 256, (240, 320, 3), dtype=np.uint8)
            for k in range(int(seconds * 15)):
                _, jpeg = cv2.imencode(".jpg", camera_image(k, base), [cv2.IMWRITE_JPEG_QUALITY, 90])
                yield cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    enc_wall, enc_cpu, enc_n = encode_alone(frames(), 15, tmp / "encode_alone.mp4")
    print(
        f"video encode alone (PyAV, LeRobot's libsvtav1 settings, one process): {enc_n} frames in {enc_wall:.1f} s "
        f"= {enc_n / enc_wall:.0f} frames/s, {enc_cpu / enc_wall:.2f} cores busy"
    )
    imp = measure([sys.executable, "-c", "import prowam_cli.main, lerobot.datasets.lerobot_dataset"])
    print(
        f"process start + imports (prowam CLI, torch, LeRobot), paid once per worker: {imp.cpu_s:.1f} CPU-s "
        f"({imp.wall_s:.1f} s), {imp.rss_max_mb} MB RSS"
    )
    runs: dict[str, Run] = {}
    configs = {f"--workers {n}": ["--workers", str(n)] for n in sorted({1, *workers})}
    if datatrove_tasks:
        tasks = str(datatrove_tasks)
        configs[f"--executor local --tasks {tasks}"] = ["--executor", "local", "--tasks", tasks]
    for name, extra in configs.items():
        out = tmp / f"out_{len(runs)}"
        runs[name] = measure(prowam("ingest", logs, "--mapping", mapping, "--out", out, "--no-progress", *extra))
        n = frames_of(out)
        shutil.rmtree(out)
        r = runs[name]
        print(
            f"ingest {name:<27} {n} frames in {r.wall_s:6.1f} s = {n / r.wall_s:5.1f} frames/s, "
            f"{r.cpu_s:.0f} CPU-s = {r.cpu_s / r.wall_s:.2f} cores busy, peak RSS {r.rss_max_mb} MB largest process, "
            f"process tree {r.rss_tree_mb} MB RSS / {r.pss_tree_mb} MB PSS"
        )
    one = runs["--workers 1"]
    busy_one = one.cpu_s / one.wall_s
    for name, extra in configs.items():
        if name == "--workers 1":
            continue
        n_par = int(extra[-1])  # workers or tasks
        usable = min(n_par, cores, episodes)
        cpu_limit = min(float(usable), cores / busy_one)
        enc_floor = enc_cpu / usable  # the encoder's CPU time spread over the usable cores
        r = runs[name]
        print(
            f"speed-up {name:<27} {one.wall_s / r.wall_s:.2f}x; limits: {n_par} workers on {cores} cores "
            f"({episodes} episodes) with one worker already keeping {busy_one:.2f} cores busy -> {cpu_limit:.2f}x; "
            f"encode alone over {usable} cores = {enc_floor:.1f} s floor, "
            f"this run {r.wall_s / enc_floor:.2f}x it"
        )


def big(tmp: Path, gb: float, fmt: str) -> None:
    suffix = {"ros1": ".bag", "mcap": ".mcap"}.get(fmt, "")
    t = time.perf_counter()
    path, n_images = big_log(tmp / f"big{suffix}", fmt, int(gb * 1e9))
    size = sum(f.stat().st_size for f in path.rglob("*")) if path.is_dir() else path.stat().st_size
    print(
        f"big log ({fmt}): {size / 1e9:.2f} GB, {n_images} raw 640x480 rgb8 images at 30 Hz + "
        f"{int(n_images / 30 * 500)} JointStates, written streaming in {time.perf_counter() - t:.1f} s"
    )
    if fmt != "mcap":  # rosbags reads bags, not standalone MCAP files
        floor_s, n_msgs = rosbags_floor(path)
        rate = size / 1e6 / floor_s
        print(f"rosbags read + deserialize every message: {n_msgs} in {floor_s:.1f} s = {rate:.0f} MB/s")
    mapping = tmp / "mapping_big.toml"
    mapping.write_text(mapping_text("/camera/image_raw"))
    out = tmp / "out_big"
    r = measure(prowam("ingest", path, "--mapping", mapping, "--out", out, "--no-progress"))
    n = frames_of(out)
    verdict = "within" if max(r.rss_max_mb, r.rss_tree_mb) < RSS_BOUND_MB else "OVER"
    print(
        f"ingest big log: {n} frames (640x480) in {r.wall_s:.1f} s = {size / 1e6 / r.wall_s:.0f} MB/s, "
        f"{r.cpu_s / r.wall_s:.2f} cores busy"
    )
    print(
        f"peak RSS: {r.rss_max_mb} MB largest process (getrusage), process tree {r.rss_tree_mb} MB RSS / "
        f"{r.pss_tree_mb} MB PSS (/proc every 50 ms); bound {RSS_BOUND_MB} MB: {verdict}"
    )
    shutil.rmtree(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8, help="episodes of the speed-up set (default 8)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each of them (default 20 s)")
    ap.add_argument(
        "--workers", type=int, nargs="+", default=[2], help="--workers counts timed against one (default 2)"
    )
    ap.add_argument(
        "--datatrove-tasks", type=int, default=2, help="tasks of the datatrove executor run (default 2; 0 skips it)"
    )
    ap.add_argument("--big-gb", type=float, default=2.0, help="size of the big log in GB (default 2)")
    ap.add_argument("--big-format", default="ros1", choices=("ros1", "mcap", "ros2-sqlite3", "ros2-mcap"))
    ap.add_argument("--tmp", type=Path, default=None, help="where to write (needs ~2.5x --big-gb free)")
    ap.add_argument("--skip-speedup", action="store_true")
    ap.add_argument("--skip-big", action="store_true")
    args = ap.parse_args()
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    print(
        f"machine: {cpu_model()}, {platform.machine()}, {os.cpu_count()} CPUs, {mem_gb:.0f} GiB, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}"
    )
    if args.tmp:
        args.tmp.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="prowam-bench-scale-", dir=args.tmp) as tmp_s:
        tmp = Path(tmp_s)
        free_gb = shutil.disk_usage(tmp).free / 1e9
        if not args.skip_big and free_gb < 2.5 * args.big_gb:
            raise SystemExit(f"{tmp}: {free_gb:.1f} GB free, the big log needs ~{2.5 * args.big_gb:.1f} GB (--tmp)")
        if not args.skip_speedup:
            speedup(tmp, args.episodes, args.seconds, args.workers, args.datatrove_tasks)
        if not args.skip_big:
            big(tmp, args.big_gb, args.big_format)
    return 0


if __name__ == "__main__":
    sys.exit(main())
