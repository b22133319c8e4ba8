"""``prowam ingest --scaffold LOG``: a starting mapping from what a log contains."""

from __future__ import annotations

import re

from prowam_data.readers import ImageRecord, JointStateRecord, LogReader, TopicInfo

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
ARRAY_TYPES = (
    "std_msgs/msg/Float64MultiArray",
    "std_msgs/msg/Float32MultiArray",
    "std_msgs/msg/Float64",
    "std_msgs/msg/Float32",
)


def _camera_name(topic: str, taken: set[str]) -> str:
    skip = {"image_raw", "image", "compressed", "color", "rgb", "image_color", "image_rect_color"}
    parts = [p for p in topic.strip("/").split("/") if p and p not in skip]
    base = re.sub(r"[^A-Za-z0-9_]", "_", parts[-1] if parts else "cam") or "cam"
    name, n = base, 1
    while name in taken:
        n += 1
        name = f"{base}{n}"
    taken.add(name)
    return name


def _first(reader: LogReader, topic: str) -> object | None:
    for rec in reader.messages([topic]):
        return rec
    return None


def _toml_list(items: list[str]) -> str:
    return "[" + ", ".join(f'"{i}"' for i in items) + "]"


def scaffold_mapping(reader: LogReader) -> str:
    """TOML text of a mapping that uses every supported topic it can place."""
    topics = reader.topics()
    by_type: dict[str, list[TopicInfo]] = {}
    for t in topics:
        by_type.setdefault(t.msgtype, []).append(t)
    cams = [t for ty in IMAGE_TYPES for t in by_type.get(ty, []) if t.count > 0]
    joints = [t for t in by_type.get("sensor_msgs/msg/JointState", []) if t.count > 0]
    arrays = [t for ty in ARRAY_TYPES for t in by_type.get(ty, []) if t.count > 0]
    strings = [t for t in by_type.get("std_msgs/msg/String", []) if t.count > 0]
    poses = [t for ty in ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/Pose") for t in by_type.get(ty, [])]
    cam_rate = min((t.rate_hz for t in cams if t.rate_hz > 0), default=0.0)
    fps = max(1, round(cam_rate)) if cam_rate else 30

    lines = [
        f"# prowam mapping scaffolded from {reader.path} ({reader.format})",
        "# Topics in the log (name, type, messages, rate):",
    ]
    for t in topics:
        note = "" if t.supported else "  [unsupported type]"
        lines.append(f"#   {t.name}  {t.msgtype}  {t.count} msgs  {t.rate_hz:.1f} Hz{note}")
    lines += ["", "[dataset]", f"fps = {fps}  # dataset grid rate", 'robot_type = ""', ""]
    lines += [
        "[sync]",
        'stamp = "header"  # header stamps where a message has one, else receive time',
        "max_staleness_s = 0.1",
        "",
    ]
    if strings:
        lines += ["[task]", 'source = "topic"', f'topic = "{strings[0].name}"', 'text = ""  # fallback', ""]
    else:
        lines += ["[task]", 'source = "fixed"', 'text = "describe the task here"', ""]
    lines += ["[robot]  # for label-gates: an example-robot-data name, or urdf + ee_frame", 'name = ""', ""]

    placed = False
    used: set[str] = set()
    for i, t in enumerate(joints):
        rec = _first(reader, t.name)
        names = list(rec.name) if isinstance(rec, JointStateRecord) else []
        key = "observation.state" if i == 0 else f"observation.state_{i}"
        lines += [f'[features."{key}"]', f'topic = "{t.name}"', 'field = "position"']
        if names:
            lines.append(f"joints = {_toml_list(names)}")
        lines += ['interpolation = "linear"', ""]
        placed = True
    for i, t in enumerate(poses):
        key = "observation.state" if not placed and i == 0 else f"observation.pose_{i}"
        lines += [f'[features."{key}"]', f'topic = "{t.name}"', 'field = "pose"  # x y z qx qy qz qw', ""]
        placed = True
    action_taken = False
    for t in arrays:
        rec = _first(reader, t.name)
        dim = len(getattr(rec, "values", ())) if rec is not None else 0
        slug = re.sub(r"[^A-Za-z0-9_]", "_", t.name.strip("/"))
        if "gripper" in t.name:
            key = "observation.gripper" if "observation.gripper" not in used else f"observation.{slug}"
        elif not action_taken and any(w in t.name for w in ("command", "cmd", "action", "target")):
            key, action_taken = "action", True
        else:
            key = f"observation.{slug}"
        used.add(key)
        lines += [
            f'[features."{key}"]',
            f'topic = "{t.name}"',
            f'field = "data"  # {dim} values; slice with data[a:b]',
            "",
        ]
        placed = True
    if not placed:
        lines += [
            "# No JointState, Pose or Float*Array topic found: map at least one numeric stream, e.g.",
            '# [features."observation.state"]',
            '# topic = "/joint_states"',
            "",
        ]
    if not action_taken and placed:
        lines += [
            "# No command topic recognised: derive the action as the next state",
            "[features.action]",
            'derive = "next_state"',
            "",
        ]
    taken: set[str] = set()
    for t in cams:
        rec = _first(reader, t.name)
        size = f" ({rec.width}x{rec.height})" if isinstance(rec, ImageRecord) and rec.width else ""
        lines += [
            f'[features."observation.images.{_camera_name(t.name, taken)}"]',
            f'topic = "{t.name}"',
            f"# no width/height: keep the source size{size}; set both to resize",
            "",
        ]
    return "\n".join(lines).rstrip() + "\n"
