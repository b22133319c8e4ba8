"""Robot registry over example-robot-data, URDF loading and state-to-``q`` mapping.

A :class:`Robot` bundles one Pinocchio ``Model`` (never mutated after loading, so it can be shared
by threads), the end-effector frame id and the names of the model's joints in ``q`` order. Each
worker creates its own ``pin.Data`` from ``robot.model`` (see :mod:`prowam_data.kinematics.fk`).

Supported joints are 1-dof revolute and prismatic joints (``nq == 1``) and URDF ``continuous``
joints, which Pinocchio models as unbounded revolute joints with ``nq == 2`` (``cos``, ``sin``):
:meth:`Robot.q_from_state` converts the recorded angle to ``(cos, sin)`` for those.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import logging
import site
import sys
import sysconfig
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from prowam_data.kinematics.errors import KinematicsError, first_line
from prowam_data.kinematics.errors import preview as _preview
from prowam_data.kinematics.mjcf import build_mjcf_model

logger = logging.getLogger(__name__)

ERD_DISTRIBUTION = "example-robot-data"
ERD_ROBOTS_RELPATH = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots"

# Pinocchio joint models this layer accepts (shortname -> kind).
_ONE_DOF_JOINTS = frozenset(
    {
        "JointModelRX",
        "JointModelRY",
        "JointModelRZ",
        "JointModelRevoluteUnaligned",
        "JointModelPX",
        "JointModelPY",
        "JointModelPZ",
        "JointModelPrismaticUnaligned",
    }
)
_CONTINUOUS_JOINTS = frozenset(
    {"JointModelRUBX", "JointModelRUBY", "JointModelRUBZ", "JointModelRevoluteUnboundedUnaligned"}
)
# When several frames share a name (e.g. the SO-100 has a link *and* a joint called "gripper"),
# the link-like frame wins.
_FRAME_TYPE_PREFERENCE = (
    pin.FrameType.OP_FRAME,
    pin.FrameType.BODY,
    pin.FrameType.FIXED_JOINT,
    pin.FrameType.JOINT,
    pin.FrameType.SENSOR,
)


@dataclass(frozen=True)
class RobotSpec:
    """A registry entry: URDF path relative to example-robot-data's ``robots`` folder, or an MJCF scene
    file inside an installed package (``mjcf = "package/relative/path.xml"``) with the robot's root body."""

    name: str
    urdf: str
    ee_frame: str
    gripper_joints: tuple[str, ...] = ()
    note: str = ""
    mjcf: str = ""
    root_body: str = ""


_PANDA_FINGERS = ("panda_finger_joint1", "panda_finger_joint2")

ROBOTS: Mapping[str, RobotSpec] = MappingProxyType(
    {
        spec.name: spec
        for spec in (
            RobotSpec("panda", "panda_description/urdf/panda.urdf", "panda_hand_tcp", _PANDA_FINGERS),
            RobotSpec("ur3", "ur_description/urdf/ur3_robot.urdf", "tool0"),
            RobotSpec("ur5", "ur_description/urdf/ur5_robot.urdf", "tool0"),
            RobotSpec("ur10", "ur_description/urdf/ur10_robot.urdf", "tool0"),
            RobotSpec("ur3_limited", "ur_description/urdf/ur3_joint_limited_robot.urdf", "tool0"),
            RobotSpec("ur5_limited", "ur_description/urdf/ur5_joint_limited_robot.urdf", "tool0"),
            RobotSpec("ur10_limited", "ur_description/urdf/ur10_joint_limited_robot.urdf", "tool0"),
            RobotSpec(
                "kinova",
                "kinova_description/robots/kinova.urdf",
                "j2s6s200_end_effector",
                note="Kinova Jaco2 j2s6s200; joints 1, 4, 6 are continuous (nq=2 each); fingers are fixed",
            ),
            RobotSpec(
                "so100",
                "so_arm_description/urdf/so100.urdf",
                "gripper",
                ("gripper",),
                note="no TCP frame in the URDF: 'gripper' is the fixed-jaw link (not the joint of that name)",
            ),
            RobotSpec("so101", "so_arm_description/urdf/so101.urdf", "gripper_frame_link", ("gripper",)),
            RobotSpec("z1", "z1_description/urdf/z1.urdf", "gripperStator", ("jointGripper",)),
            RobotSpec("xarm7", "xarm_description/urdf/xarm7.urdf", "link_eef"),
            RobotSpec(
                "metaworld_sawyer",
                "",
                "endEffector",
                ("r_close", "l_close"),
                note="Meta-World v3's Rethink Sawyer (MJCF, needs metaworld); 'endEffector' is the site on the "
                "hand body; Meta-World's own tcp_center is the midpoint of the finger pads",
                mjcf="metaworld/assets/sawyer_xyz/sawyer_pick_place_v3.xml",
                root_body="base",
            ),
        )
    }
)


def robot_names() -> tuple[str, ...]:
    """Names of the registered robots, sorted."""
    return tuple(sorted(ROBOTS))


def _candidate_robot_dirs() -> list[Path]:
    """Where example-robot-data's ``robots`` folder may be, most specific first."""
    candidates: list[Path] = []
    # 1. the installed distribution's own file list
    try:
        dist = importlib.metadata.distribution(ERD_DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        dist = None
    if dist is not None:
        candidates.append(Path(str(dist.locate_file(ERD_ROBOTS_RELPATH))))
    # 2. the interpreter's site-packages folders and sys.path
    for key in ("purelib", "platlib"):
        candidates.append(Path(sysconfig.get_paths()[key]) / ERD_ROBOTS_RELPATH)
    candidates.extend(Path(p) / ERD_ROBOTS_RELPATH for p in site.getsitepackages())
    candidates.extend(Path(p) / ERD_ROBOTS_RELPATH for p in sys.path if p)
    return list(dict.fromkeys(candidates))


@cache
def find_robots_dir() -> Path:
    """Return example-robot-data's ``.../cmeel.prefix/share/example-robot-data/robots`` folder.

    Its parent's parent (``.../cmeel.prefix/share``) is the ``package_dirs`` entry that resolves
    ``package://`` mesh URIs, should a caller need meshes.
    """
    candidates = _candidate_robot_dirs()
    for robots_dir in candidates:
        if robots_dir.is_dir():
            return robots_dir
    raise KinematicsError(
        f"example-robot-data not found: expected a folder {ERD_ROBOTS_RELPATH} in the "
        f"'{ERD_DISTRIBUTION}' distribution or on sys.path (looked in {len(candidates)} places)"
    )


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def package_file(relpath: str) -> Path:
    """``package/rest/of/path`` inside the installed package ``package``."""
    package, _, rest = relpath.partition("/")
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise KinematicsError(f"package {package!r} (for {relpath}) is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / rest


@cache
def _build_model(path: str, sha256: str, root_body: str = "") -> pin.Model:
    """Parse a URDF (or, with ``root_body``, an MJCF scene's robot) once per (path, content, root); the
    sha256 key reloads an edited file."""
    del sha256  # only part of the cache key
    if root_body:
        return build_mjcf_model(Path(path), root_body, f"MJCF {path}")
    try:
        return pin.buildModelFromUrdf(path)
    except (RuntimeError, ValueError) as exc:
        raise KinematicsError(f"URDF {path}: Pinocchio could not parse it ({first_line(exc)})") from exc


def _find_frame_id(model: pin.Model, frame: str, where: str) -> int:
    """Id of the frame called ``frame``, preferring link-like frames when names collide."""
    matches = [i for i, f in enumerate(model.frames) if f.name == frame]
    if not matches:
        available = [f.name for f in model.frames if f.type in (pin.FrameType.BODY, pin.FrameType.OP_FRAME)]
        raise KinematicsError(f"{where}: no frame {frame!r} in the model; link frames are {_preview(available)}")
    matches.sort(key=lambda i: _FRAME_TYPE_PREFERENCE.index(model.frames[i].type))
    if len(matches) > 1:
        logger.debug(
            "%s: %d frames named %r, using the %s one", where, len(matches), frame, model.frames[matches[0]].type
        )
    return matches[0]


def _check_joints(model: pin.Model, where: str) -> None:
    """Accept only 1-dof revolute/prismatic joints and continuous (nq=2, nv=1) joints."""
    for j in range(1, model.njoints):
        joint = model.joints[j]
        kind = joint.shortname()
        if kind in _ONE_DOF_JOINTS and joint.nq == 1 and joint.nv == 1:
            continue
        if kind in _CONTINUOUS_JOINTS and joint.nq == 2 and joint.nv == 1:
            continue
        raise KinematicsError(
            f"{where}: joint {model.names[j]!r} is a {kind} (nq={joint.nq}, nv={joint.nv}); "
            "expected 1-dof revolute/prismatic or continuous joints only"
        )


@dataclass(frozen=True, eq=False)
class Robot:
    """One loaded robot. ``model`` is shared and must not be mutated; create a ``pin.Data`` per worker.

    ``urdf_path`` / ``urdf_sha256`` name the description file it was built from: a URDF, or for an MJCF
    robot (``root_body`` set) the scene file."""

    name: str
    urdf_path: Path
    urdf_sha256: str
    ee_frame: str
    model: pin.Model = field(repr=False)
    ee_frame_id: int
    joint_names: tuple[str, ...]
    gripper_joints: tuple[str, ...] = ()
    root_body: str = ""  # MJCF robots: the scene's body whose subtree is the robot (urdf_path is the scene)
    _idx_q: tuple[int, ...] = field(init=False, repr=False)
    _joint_nq: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # cache the q layout of each joint (index 0 of model.joints is the universe)
        joints = [self.model.joints[j] for j in range(1, self.model.njoints)]
        object.__setattr__(self, "_idx_q", tuple(int(jm.idx_q) for jm in joints))
        object.__setattr__(self, "_joint_nq", tuple(int(jm.nq) for jm in joints))

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def arm_joints(self) -> tuple[str, ...]:
        """Model joints that are not gripper joints."""
        return tuple(n for n in self.joint_names if n not in self.gripper_joints)

    @property
    def continuous_joints(self) -> tuple[str, ...]:
        """Joints whose ``q`` is ``(cos, sin)`` of the recorded angle."""
        return tuple(n for n, k in zip(self.joint_names, self._joint_nq, strict=True) if k == 2)

    def neutral(self) -> np.ndarray:
        """Pinocchio's neutral configuration, shape (nq,)."""
        return np.asarray(pin.neutral(self.model), dtype=np.float64)

    def q_index(self, state_names: Sequence[str], joint_map: Mapping[str, str] | None = None) -> np.ndarray:
        """For each model joint (``joint_names`` order), the state column that feeds it, or -1.

        State names match model joint names exactly, or through ``joint_map`` ``{state_name:
        model_joint_name}`` (which takes precedence). Joints left at -1 get their neutral value in
        :meth:`q_from_state`; they are logged. Raises :class:`KinematicsError` if no arm joint is fed.
        """
        state_names = [str(s) for s in state_names]
        joint_map = dict(joint_map or {})
        where = f"robot {self.name!r}"
        # 1. validate the map targets
        unknown = sorted(set(joint_map.values()) - set(self.joint_names))
        if unknown:
            raise KinematicsError(
                f"{where}: joint_map targets {_preview(unknown)} are not model joints {_preview(self.joint_names)}"
            )
        relevant = [s for s in state_names if s in joint_map or s in self.joint_names]
        duplicates = sorted({s for s in relevant if relevant.count(s) > 1})
        if duplicates:
            raise KinematicsError(f"{where}: duplicate state names {_preview(duplicates)}")
        # 2. resolve each state column to a model joint: joint_map entries first, then exact names
        column_of: dict[str, int] = {}
        mapped = [(col, joint_map[s]) for col, s in enumerate(state_names) if s in joint_map]
        exact = [(col, s) for col, s in enumerate(state_names) if s not in joint_map and s in self.joint_names]
        for col, joint in mapped:
            if joint in column_of:
                raise KinematicsError(
                    f"{where}: joint_map feeds joint {joint!r} from two state columns "
                    f"{state_names[column_of[joint]]!r} and {state_names[col]!r}"
                )
            column_of[joint] = col
        for col, joint in exact:
            column_of.setdefault(joint, col)
        # 3. report missing joints, fail if no arm joint is fed
        index = np.array([column_of.get(n, -1) for n in self.joint_names], dtype=np.int64)
        arm = self.arm_joints
        if not any(n in column_of for n in arm):
            raise KinematicsError(
                f"{where}: none of the arm joints {_preview(arm)} found in state names {_preview(state_names)}"
                + (f" (joint_map keys {_preview(list(joint_map))})" if joint_map else "")
                + "; pass joint_map={state_name: model_joint_name}"
            )
        missing = self.missing_joints(index)
        missing_arm = [n for n in missing if n not in self.gripper_joints]
        if missing_arm:
            logger.warning("%s: arm joints %s not in the state, using their neutral value", where, missing_arm)
        elif missing:
            logger.info("%s: joints %s not in the state, using their neutral value", where, list(missing))
        return index

    def missing_joints(self, index: np.ndarray) -> tuple[str, ...]:
        """Model joints that ``index`` (from :meth:`q_index`) leaves at their neutral value."""
        return tuple(n for n, col in zip(self.joint_names, np.asarray(index), strict=True) if col < 0)

    def q_from_state(self, state: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Build ``q`` (T, nq) from a state array (T, D) and :meth:`q_index`'s ``index``.

        NaN state values stay NaN in ``q`` (the FK marks those rows invalid).
        """
        state = np.asarray(state, dtype=np.float64)
        index = np.asarray(index, dtype=np.int64)
        where = f"robot {self.name!r}"
        if state.ndim != 2:
            raise KinematicsError(f"{where}: state must be 2-D (T, D), got shape {state.shape}")
        if index.shape != (len(self.joint_names),):
            raise KinematicsError(
                f"{where}: index must have one entry per model joint ({len(self.joint_names)}), got {index.shape}"
            )
        if index.size and int(index.max()) >= state.shape[1]:
            raise KinematicsError(f"{where}: index refers to column {int(index.max())}, state has {state.shape[1]}")
        # 1. start from the neutral configuration
        q = np.tile(self.neutral(), (state.shape[0], 1))
        # 2. copy the fed joints; continuous joints take (cos, sin) of the recorded angle
        for col, iq, nq in zip(index, self._idx_q, self._joint_nq, strict=True):
            if col < 0:
                continue
            if nq == 1:
                q[:, iq] = state[:, col]
            else:
                q[:, iq] = np.cos(state[:, col])
                q[:, iq + 1] = np.sin(state[:, col])
        return q


def load_robot(
    name: str = "", urdf: str | Path = "", ee_frame: str = "", mjcf: str | Path = "", root_body: str = ""
) -> Robot:
    """Load a registered robot by ``name``, any ``urdf`` file with its ``ee_frame``, or the robot in an
    ``mjcf`` scene file: the subtree of ``root_body``, with ``ee_frame`` a body or site name.

    With a file, ``name`` is free text (default: the file stem); if it is also a registered name,
    that entry's ee frame, gripper joints (and root body) are the defaults. ``ee_frame`` overrides the
    registry.
    """
    spec = ROBOTS.get(name) if name else None
    # 1. resolve the description file
    if urdf and mjcf:
        raise KinematicsError(f"load_robot takes a urdf ({urdf}) or an mjcf ({mjcf}) file, not both")
    if urdf or mjcf:
        path = Path(urdf or mjcf).expanduser()
        name = name or path.stem
    elif name:
        if spec is None:
            raise KinematicsError(
                f"unknown robot {name!r}; known robots are {list(robot_names())}, or pass urdf= or mjcf="
            )
        path = package_file(spec.mjcf) if spec.mjcf else find_robots_dir() / spec.urdf
    else:
        raise KinematicsError(f"load_robot needs a robot name (one of {list(robot_names())}), a urdf or an mjcf path")
    is_mjcf = bool(mjcf) or (not urdf and spec is not None and bool(spec.mjcf))
    root_body = (root_body or (spec.root_body if spec else "")) if is_mjcf else ""
    where = f"robot {name!r} ({'MJCF' if is_mjcf else 'URDF'} {path})"
    if not path.is_file():
        raise KinematicsError(f"{where}: {'MJCF' if is_mjcf else 'URDF'} file not found")
    if is_mjcf and not root_body:
        raise KinematicsError(f"{where}: root_body is required for an MJCF scene (the body whose subtree is the robot)")
    ee_frame = ee_frame or (spec.ee_frame if spec else "")
    if not ee_frame:
        raise KinematicsError(f"{where}: ee_frame is required for a robot that is not in the registry")
    # 2. parse the file (cached per path, content and root body)
    path = path.resolve()
    sha256 = _sha256(path)
    model = _build_model(str(path), sha256, root_body)
    # 3. check the joints and the end-effector frame
    _check_joints(model, where)
    ee_frame_id = _find_frame_id(model, ee_frame, where)
    joint_names = tuple(str(model.names[j]) for j in range(1, model.njoints))
    gripper_joints = tuple(j for j in (spec.gripper_joints if spec else ()) if j in joint_names)
    logger.debug(
        "loaded %s: nq=%d, joints %s, ee frame %r (id %d)", where, model.nq, joint_names, ee_frame, ee_frame_id
    )
    return Robot(
        name=name,
        urdf_path=path,
        urdf_sha256=sha256,
        ee_frame=ee_frame,
        model=model,
        ee_frame_id=ee_frame_id,
        joint_names=joint_names,
        gripper_joints=gripper_joints,
        root_body=root_body,
    )
