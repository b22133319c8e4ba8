"""What the benches share: the CPU's name, the synthetic-log mapping, the rosbags floor, frame counts.

Imported as ``from _common import ...``: a bench runs as ``python bench/NAME.py``, which puts
``bench/`` on ``sys.path``; prowam itself is installed (``scripts/setup.sh``).
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

JOINTS = [f"joint{i}" for i in range(1, 8)] + ["finger_joint1", "finger_joint2"]
# the mapping of the synthetic bench logs: .format(joints=json.dumps(JOINTS), camera=TOPIC)
MAPPING = """
[dataset]
fps = 15
[task]
source = "topic"
topic = "/instruction"
[features."observation.state"]
topic = "/joint_states"
joints = {joints}
interpolation = "linear"
[features.action]
topic = "/joint_command"
field = "data[0:7]"
[features."observation.images.cam"]
topic = "{camera}"
"""


def mapping_text(camera: str = "/camera/image/compressed") -> str:
    return MAPPING.format(joints=json.dumps(JOINTS), camera=camera)


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (Linux), else whatever platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def prowam(*args: str | Path) -> list[str]:
    """The command line of this environment's ``prowam`` with ``args``.

    The console script beside the interpreter (a virtual environment), else ``python -m
    prowam_cli`` (prowam installed with ``pip --target``, as ``bench/device_check.sh`` does)."""
    script = Path(sys.executable).parent / "prowam"
    head = [str(script)] if script.is_file() else [sys.executable, "-m", "prowam_cli"]
    return [*head, *map(str, args)]


def rosbags_floor(path: Path) -> tuple[float, int]:
    """(seconds, messages) to read and deserialize every message of ``path`` with plain rosbags."""
    from rosbags.highlevel import AnyReader

    t = time.perf_counter()
    n = 0
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return time.perf_counter() - t, n


def frames_of(dataset: Path) -> int:
    """Frames of an ingested LeRobot dataset (``meta/info.json``)."""
    return int(json.loads((dataset / "meta" / "info.json").read_text())["total_frames"])
