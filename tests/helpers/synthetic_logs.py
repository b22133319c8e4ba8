"""Small synthetic episodes (joint states, commands, JPEG camera, instruction) with knobs to break them.

Imported by tests as ``synthetic_logs`` (tests/conftest.py puts this folder on sys.path).
"""

from __future__ import annotations

import cv2
import numpy as np

from prowam_data.readers.logwriter import LogMessage, f64_array, header

JOINTS = ["j1", "j2", "j3"]
TYPES = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/cmd": "std_msgs/msg/Float64MultiArray",
    "/cam/compressed": "sensor_msgs/msg/CompressedImage",
    "/instruction": "std_msgs/msg/String",
}
MAPPING = """
[dataset]
fps = 10
[task]
source = "topic"
topic = "/instruction"
[features."observation.state"]
topic = "/joint_states"
joints = ["j1", "j2", "j3"]
interpolation = "linear"
[features.action]
topic = "/cmd"
field = "data[0:3]"
[features."observation.images.cam"]
topic = "/cam/compressed"
width = 32
height = 24
"""
T0 = 1_600_000_000 * 10**9


def jpeg(k: int) -> bytes:
    img = np.zeros((24, 32, 3), np.uint8)
    img[:, : (k % 32) + 1] = (40, 200, 90)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def episode_messages(
    seconds: float = 1.5,
    *,
    nan_at: int | None = None,
    back_at: int | None = None,
    corrupt_jpeg_at: int | None = None,
    short_joints_at: int | None = None,
    drop_topic: str | None = None,
    task: str = "move",
) -> list[LogMessage]:
    msgs: list[LogMessage] = []
    n_js = int(seconds * 50)
    for k in range(n_js + 1):
        t = T0 + k * 20_000_000
        stamp_t = t - 30_000_000 if back_at == k else t
        q = [0.1 * k, -0.05 * k, float(np.sin(k / 10))]
        if nan_at == k:
            q[1] = float("nan")
        names = JOINTS[:2] if short_joints_at == k else JOINTS
        msgs.append(
            LogMessage(
                t + 1000,
                "/joint_states",
                {"header": header(stamp_t), "name": names, "position": q[: len(names)], "velocity": [], "effort": []},
                k,
            )
        )
        msgs.append(LogMessage(t + 500, "/cmd", f64_array([q[0] + 0.1, q[1], q[2], 9.0]), k))
    for k in range(int(seconds * 10) + 1):
        t = T0 + k * 100_000_000
        data = b"\xff\xd8\xff\xe0 not really a jpeg" if corrupt_jpeg_at == k else jpeg(k)
        msgs.append(
            LogMessage(
                t + 20_000_000, "/cam/compressed", {"header": header(t, "cam"), "format": "jpeg", "data": data}, k
            )
        )
    msgs.append(LogMessage(T0, "/instruction", {"data": task}, 0))
    msgs = [m for m in msgs if m.topic != drop_topic]
    return sorted(msgs, key=lambda m: m.t_ns)
