"""``prowam ingest --scaffold LOG``: a starting mapping from what a log contains.

Bags: one feature per JointState, Pose and Float array topic; JointState topics with
disjoint joint names (one per arm) become one ``observation.state`` with a source per
arm, and several gripper or command topics then become one feature each with a source
per arm. HDF5 episode files: one feature per dataset of the episode group (see
:func:`scaffold_hdf5`). Every scaffold loads, and ingests the log it came from as it is.
"""

from __future__ import annotations

import re

from prowam_data.readers import Hdf5Reader, ImageRecord, JointStateRecord, LogReader, TopicInfo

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


def _sources(items: list[tuple[str, list[str]]], key: str = "topic") -> list[str]:
    """``sources = [...]`` lines: one ``{ topic = ..., <extra> }`` per item."""
    lines = ["sources = ["]
    for name, extra in items:
        lines.append("  { " + ", ".join([f'{key} = "{name}"', *extra]) + " },")
    return [*lines, "]"]


def scaffold_mapping(reader: LogReader) -> str:
    """TOML text of a mapping that uses every supported topic it can place."""
    if isinstance(reader, Hdf5Reader):
        return scaffold_hdf5(reader)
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
    joint_names: list[list[str]] = []
    for t in joints:
        rec = _first(reader, t.name)
        joint_names.append(list(rec.name) if isinstance(rec, JointStateRecord) else [])
    flat = [n for names in joint_names for n in names]
    per_arm = len(joints) >= 2 and all(joint_names) and len(set(flat)) == len(flat)  # disjoint: one topic per arm
    arms = len(joints) if per_arm else 1
    lines += ["[robot]  # for label-gates: an example-robot-data name, or urdf + ee_frame", 'name = ""']
    if per_arm:
        lines.append(f"arms = {arms}  # one JointState topic per arm; label-gates takes one [[arm]] table each")
    lines.append("")

    placed = False
    used: set[str] = set()
    if per_arm:
        lines += ['[features."observation.state"]  # one source per arm, concatenated in this order']
        items = [
            (t.name, ['field = "position"', f"joints = {_toml_list(n)}"])
            for t, n in zip(joints, joint_names, strict=True)
        ]
        lines += [*_sources(items), 'interpolation = "linear"', ""]
        placed = True
    for i, t in enumerate([] if per_arm else joints):
        names = joint_names[i]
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
    grippers = [t for t in arrays if "gripper" in t.name]
    commands = [t for t in arrays if "gripper" not in t.name and _is_command(t.name)]
    for key, group in (("observation.gripper", grippers), ("action", commands)):
        if per_arm and len(group) == arms:  # one topic per arm: one feature, a source each
            lines += [f'[features."{key}"]  # one source per arm', *_sources([(t.name, []) for t in group]), ""]
            used.add(key)
            action_taken = action_taken or key == "action"
            arrays = [t for t in arrays if t not in group]
    for t in arrays:
        rec = _first(reader, t.name)
        dim = len(getattr(rec, "values", ())) if rec is not None else 0
        slug = re.sub(r"[^A-Za-z0-9_]", "_", t.name.strip("/"))
        if "gripper" in t.name:
            key = "observation.gripper" if "observation.gripper" not in used else f"observation.{slug}"
        elif not action_taken and _is_command(t.name):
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


def _is_command(topic: str) -> bool:
    return any(w in topic for w in ("command", "cmd", "action", "target"))


STATE_KEYS = ("qpos", "joint_states", "joint_pos", "robot0_joint_pos")
GRIPPER_KEYS = ("gripper_states", "gripper_qpos", "robot0_gripper_qpos")
ACTION_KEYS = ("action", "actions")


def scaffold_hdf5(reader: Hdf5Reader) -> str:
    """TOML text of a mapping for an HDF5 episode file: state, action, the other rows, every camera.

    ACT: every dataset under ``/observations`` and ``/action``; robomimic / LIBERO: every
    ``obs/<key>`` and ``actions`` of the demo groups (images flipped upright). The rate
    is the file's own where it records one, else 50 Hz (ACT / ALOHA's recording rate).
    """
    topics = [t for t in reader.topics() if t.supported]
    robomimic = reader.layout == "robomimic"
    if robomimic:
        topics = [t for t in topics if t.name.startswith("obs/") or t.name == "actions"]
    meta = reader.metadata()
    rate = reader.file_rate_hz
    fps = max(1, round(rate)) if rate else 50
    lines = [
        f"# prowam mapping scaffolded from {reader.path} ({reader.format})",
        f"# Datasets of {reader.where} (name, kind, dtype and shape):",
    ]
    lines += [f"#   {t.name}  {t.msgtype}" for t in reader.topics()]
    if robomimic:
        lines.append(f"# {meta.get('demos', '?')} demo groups; each becomes an episode <file>#<demo>")
    lines += ["", "[dataset]", f"fps = {fps}  # dataset grid rate", 'robot_type = ""', ""]
    lines += ["[hdf5]"]
    if rate:
        lines.append(f"rate_hz = {rate:g}  # the file's own rate (env_args control_freq); rows carry no stamps")
    else:
        lines.append(f"rate_hz = {fps}  # the file records no rate: ACT / ALOHA record at 50 Hz; rows carry no stamps")
    if robomimic:
        masks = _masks(reader)
        if masks:
            lines.append(f'# mask = "{masks[0]}"  # only the demos of mask/<name> (the file has: {", ".join(masks)})')
        lines.append("# success_only = true  # skip demos whose success attribute is false")
    lines.append("")
    if "problem_info.language_instruction" in meta:
        lines += ["[task]", 'source = "attribute"', 'key = "problem_info.language_instruction"', ""]
    else:
        lines += ["[task]", 'source = "fixed"', 'text = "describe the task here"', ""]
    lines += ["[robot]  # for label-gates: an example-robot-data name, or urdf + ee_frame", 'name = ""', ""]
    numeric = [t for t in topics if t.msgtype.startswith("hdf5/array")]
    cams = [t for t in topics if not t.msgtype.startswith("hdf5/array")]
    leaf = {t.name: t.name.rsplit("/", 1)[-1] for t in topics}
    state = next((t for k in STATE_KEYS for t in numeric if leaf[t.name] == k), numeric[0] if numeric else None)
    action = next((t for k in ACTION_KEYS for t in numeric if leaf[t.name] == k and t is not state), None)
    gripper = next((t for k in GRIPPER_KEYS for t in numeric if leaf[t.name] == k), None)
    if state is None:
        lines += ["# No numeric dataset found: map at least one, e.g.", '# [features."observation.state"]', ""]
    taken = {"state", "gripper"}
    for t in numeric:
        if t is state:
            key = "observation.state"
        elif t is action:
            key = "action"
        elif t is gripper:
            key = "observation.gripper"
        else:
            slug = re.sub(r"[^A-Za-z0-9_]", "_", leaf[t.name]).strip("_") or "values"
            slug = {"qvel": "velocity"}.get(slug, slug)
            while slug in taken:
                slug += "_"
            taken.add(slug)
            key = f"observation.{slug}"
        lines += [f'[features."{key}"]', f'dataset = "{t.name}"', ""]
    if state is not None and action is None:
        lines += ["# No action dataset recognised: derive the action as the next state", "[features.action]"]
        lines += ['derive = "next_state"', ""]
    cam_names: set[str] = set()
    for t in cams:
        cam = _camera_name(re.sub(r"_(rgb|image)$", "", leaf[t.name]), cam_names)
        lines += [f'[features."observation.images.{cam}"]', f'dataset = "{t.name}"']
        if robomimic:
            lines.append('flip = "vertical"  # robomimic / LIBERO store images upside down')
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _masks(reader: Hdf5Reader) -> list[str]:
    try:
        return sorted(reader._file["mask"].keys()) if "mask" in reader._file else []  # noqa: SLF001
    except (KeyError, OSError, TypeError, ValueError):
        return []
