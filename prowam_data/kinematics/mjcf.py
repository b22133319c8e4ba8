"""Robots described in MJCF (MuJoCo XML): the robot's subtree of a scene file as a Pinocchio ``Model``.

A simulator's scene file holds the robot beside tables, objects, mocap bodies and cameras, and
Pinocchio's MJCF parser reads only the first body under ``<worldbody>``. So the scene is compiled by
MuJoCo first (includes, defaults and ``<compiler>`` settings resolved), written back as one flat file
(``mujoco.mj_saveLastXML``), and every top-level element but the robot's root body is dropped, with
the parts that refer to other bodies (equality constraints, actuators, sensors, tendons, contact
pairs, keyframes). The root body keeps its world placement: a root nested under joint-free bodies
gets the pose MuJoCo computes for it at ``qpos0``. It hangs below an added body at the origin
(``MOUNT_BODY``), since Pinocchio drops the pose of the first body under ``<worldbody>``.

Pinocchio also misplaces a site on a body without joints of its own (merged into its parent's
joint) when that body is rotated: Meta-World's Sawyer ``endEffector`` site, on the hand, came out
2.45 cm from MuJoCo's while every body frame agreed. Each site's frame is therefore rebuilt from its
body's frame and the site's local pose in the compiled MuJoCo model. Without the mount, the bodies
of a test scene were up to 0.68 m off; with the saved file's 6-digit numbers, 3.9e-7. With all
three, bodies and sites equal MuJoCo's ``xpos`` / ``site_xpos`` to 1e-9 m or better
(``tests/prowam_data/kinematics/test_mjcf.py``).

MuJoCo is imported only here, when an MJCF robot is loaded.
"""

from __future__ import annotations

import logging
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from prowam_data.kinematics.errors import KinematicsError, first_line, preview

logger = logging.getLogger(__name__)

# the joint-free body at the world origin that carries the robot's root (Pinocchio ignores the pose of the
# first body under <worldbody>, so the root's own pose must sit one level down)
MOUNT_BODY = "prowam_world_mount"
# top-level MJCF sections that name bodies, joints or sites outside the robot's subtree
_DROPPED_SECTIONS = ("equality", "actuator", "sensor", "tendon", "contact", "keyframe")


def _mujoco(where: str) -> Any:
    try:
        import mujoco
    except ImportError as err:
        raise KinematicsError(f"{where}: loading an MJCF robot needs the mujoco package (pip install mujoco)") from err
    return mujoco


def compile_scene(path: Path, where: str) -> Any:
    """The scene's compiled ``mujoco.MjModel``."""
    mujoco = _mujoco(where)
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:
        raise KinematicsError(f"{where}: MuJoCo could not compile it ({first_line(err)})") from err


def robot_subtree_xml(scene: Any, root_body: str, where: str) -> str:
    """Flat MJCF text holding only ``root_body``'s subtree, placed where it is in the scene at ``qpos0``."""
    mujoco = _mujoco(where)
    with tempfile.TemporaryDirectory(prefix="prowam_mjcf_") as tmp:
        flat = Path(tmp) / "flat.xml"
        mujoco.mj_saveLastXML(str(flat), scene)
        tree = ET.parse(flat)
    root = tree.getroot()
    worldbody = root.find("worldbody")
    body = None if worldbody is None else next((b for b in worldbody.iter("body") if b.get("name") == root_body), None)
    if worldbody is None or body is None:
        names = [mujoco.mj_id2name(scene, mujoco.mjtObj.mjOBJ_BODY, i) or "" for i in range(1, scene.nbody)]
        raise KinematicsError(f"{where}: no body {root_body!r} in the scene; its bodies are {preview(names)}")
    bid = mujoco.mj_name2id(scene, mujoco.mjtObj.mjOBJ_BODY, root_body)
    ancestor = int(scene.body_parentid[bid])
    while ancestor != 0:  # the root's placement may only come from fixed bodies
        if scene.body_jntnum[ancestor] > 0:
            parent = mujoco.mj_id2name(scene, mujoco.mjtObj.mjOBJ_BODY, ancestor)
            raise KinematicsError(f"{where}: root body {root_body!r} hangs below body {parent!r}, which has joints")
        ancestor = int(scene.body_parentid[ancestor])
    data = mujoco.MjData(scene)
    mujoco.mj_kinematics(scene, data)
    for child in list(worldbody):
        worldbody.remove(child)
    _exact_placements(scene, body, mujoco)
    body.set("pos", _numbers(data.xpos[bid]))  # the root's pose in the world, not in its parent
    body.set("quat", _numbers(data.xquat[bid]))
    mount = ET.SubElement(worldbody, "body", {"name": MOUNT_BODY})  # Pinocchio drops a top-level body's pose
    mount.append(body)
    for section in _DROPPED_SECTIONS:
        for element in root.findall(section):
            root.remove(element)
    return ET.tostring(root, encoding="unicode")


def _numbers(values: Any) -> str:
    return " ".join(repr(float(v)) for v in values)


def _exact_placements(scene: Any, body: ET.Element, mujoco: Any) -> None:
    """Body poses, joint axes and anchors of the subtree from the compiled model, at full precision (the
    saved XML rounds them to 6 digits, about 3e-7 rad of rotation on a long chain)."""
    for element in body.iter("body"):
        bid = mujoco.mj_name2id(scene, mujoco.mjtObj.mjOBJ_BODY, element.get("name") or "")
        if bid < 0:
            continue
        element.set("pos", _numbers(scene.body_pos[bid]))
        element.set("quat", _numbers(scene.body_quat[bid]))
        for attr in ("euler", "axisangle", "xyaxes", "zaxis"):
            element.attrib.pop(attr, None)
        for joint in element.findall("joint"):
            jid = mujoco.mj_name2id(scene, mujoco.mjtObj.mjOBJ_JOINT, joint.get("name") or "")
            if jid >= 0:
                joint.set("pos", _numbers(scene.jnt_pos[jid]))
                joint.set("axis", _numbers(scene.jnt_axis[jid]))


def build_mjcf_model(path: Path, root_body: str, where: str) -> pin.Model:
    """Pinocchio ``Model`` of ``root_body``'s subtree of the scene at ``path``, sites rebuilt."""
    mujoco = _mujoco(where)
    scene = compile_scene(path, where)
    text = robot_subtree_xml(scene, root_body, where)
    with tempfile.TemporaryDirectory(prefix="prowam_mjcf_") as tmp:
        sub = Path(tmp) / "robot.xml"
        sub.write_text(text)
        try:
            model = pin.buildModelFromMJCF(str(sub))
        except (RuntimeError, ValueError) as err:
            raise KinematicsError(f"{where}: Pinocchio could not parse the robot subtree ({first_line(err)})") from err
    for sid in range(scene.nsite):
        name = mujoco.mj_id2name(scene, mujoco.mjtObj.mjOBJ_SITE, sid)
        if not name or not model.existFrame(name):
            continue
        body_name = mujoco.mj_id2name(scene, mujoco.mjtObj.mjOBJ_BODY, int(scene.site_bodyid[sid]))
        if not model.existFrame(body_name, pin.FrameType.BODY):
            continue
        body_frame = model.frames[model.getFrameId(body_name, pin.FrameType.BODY)]
        w, x, y, z = (float(v) for v in scene.site_quat[sid])  # MuJoCo: (w, x, y, z)
        local = pin.SE3(pin.Quaternion(w, x, y, z).matrix(), np.asarray(scene.site_pos[sid], dtype=np.float64))
        fid = model.getFrameId(name)
        frame = model.frames[fid]
        frame.parentJoint = body_frame.parentJoint
        frame.parentFrame = model.getFrameId(body_name, pin.FrameType.BODY)
        frame.placement = body_frame.placement * local  # oMsite = oMjoint * jointMbody * bodyMsite
        model.frames[fid] = frame  # (the binding hands out a reference today; a copy would need this)
    logger.debug("%s: %d joints, %d frames from body %r", where, model.njoints - 1, model.nframes, root_body)
    return model
