"""A two-arm log: one JointState and one std_msgs/Float64 gripper-width topic per arm (imported as ``bimanual_logs``).

The arms are two Pandas whose joints are named ``left_panda_joint1..7`` and
``right_panda_joint1..7``; the grippers close and open at different times.
"""

from __future__ import annotations

import numpy as np

from prowam_data.readers.logwriter import LogMessage, header

T0 = 1_700_000_000 * 10**9
RATE_HZ = 50
SECONDS = 3.6
ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
ARMS = {  # name -> (base xyz, base rpy, gripper close / open times in s)
    "left": ((0.0, 0.35, 0.0), (0.0, 0.0, 0.0), (1.0, 2.0)),
    "right": ((0.1, -0.35, 0.02), (0.1, -0.2, 2.5), (1.6, 2.6)),
}
TYPES = {
    "/left/joint_states": "sensor_msgs/msg/JointState",
    "/right/joint_states": "sensor_msgs/msg/JointState",
    "/left/gripper_width": "std_msgs/msg/Float64",
    "/right/gripper_width": "std_msgs/msg/Float64",
}


def q_of(arm: str, t_s: float) -> np.ndarray:
    phase = 0.0 if arm == "left" else 1.0
    q0 = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8])
    return q0 + 0.3 * np.sin(0.8 * t_s + phase + np.arange(7) / 3)


def width_of(arm: str, t_s: float) -> float:
    close, open_ = ARMS[arm][2]
    return 0.0 if close <= t_s < open_ else 0.08


def two_arm_messages() -> list[LogMessage]:
    msgs = []
    for k in range(int(SECONDS * RATE_HZ) + 1):
        t = T0 + k * (10**9 // RATE_HZ)
        t_s = k / RATE_HZ
        for arm in ARMS:
            names = [f"{arm}_{j}" for j in ARM_JOINTS]
            js = {"header": header(t), "name": names, "position": list(q_of(arm, t_s)), "velocity": [], "effort": []}
            msgs.append(LogMessage(t, f"/{arm}/joint_states", js, k))
            msgs.append(LogMessage(t, f"/{arm}/gripper_width", {"data": width_of(arm, t_s)}, k))
    return msgs
