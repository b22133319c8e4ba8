"""``prowam label-gates``: FK, interaction anchors and gate targets for every frame of a dataset.

Works on any LeRobot v3 dataset: the robot, the state key, the joint names and the
gripper key come from the label config (or CLI flags), falling back to what
``prowam ingest`` recorded in ``meta/prowam.json``.

Large datasets: the data files are streamed (only the state and gripper columns,
one batch at a time) and episodes are labeled by ``workers`` processes, each with
its own Pinocchio ``Data``; results are collected in episode order, so the labels
do not depend on ``workers``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from prowam_data import __version__
from prowam_data.constants import (
    ANCHOR_GRIPPER,
    ANCHOR_HEIGHT,
    ANCHOR_MOTION,
    EE_POS,
    EE_SPEED,
    GATE_TARGET,
    GATE_VALID,
    INTERACTION,
)
from prowam_data.dataset import (
    Dataset,
    DatasetError,
    DatasetMeta,
    EpisodeRows,
    feature_info,
    require_dataset,
    write_features,
)
from prowam_data.fsutil import exclusive_lock
from prowam_data.kinematics import KinematicsError, Robot, base_pose, ee_positions, ee_speeds, load_robot, robot_names
from prowam_data.labels.config import ArmSpec, LabelConfig
from prowam_data.labels.gates import EpisodeLabels, label_episode, perturb
from prowam_data.labels.timeline import plot_timeline
from prowam_data.labels.workers import map_ordered

logger = logging.getLogger(__name__)

META_KEY = "label_gates"


@dataclass
class Arm:
    """One arm resolved against a dataset: its model, state columns, base, gripper column."""

    robot: Robot
    q_index: np.ndarray
    base: Any  # pin.SE3
    gripper_col: int | None


@dataclass
class EpisodeSummary:
    episode_index: int
    task: str
    frames: int
    valid_fraction: float
    interaction_fraction: float
    grasps: int
    releases: int
    events: int
    motion_used: bool
    invalid_reason: str
    plot: str = ""


@dataclass
class GateReport:
    episodes: list[EpisodeSummary] = field(default_factory=list)
    flipped: int = 0  # labels flipped by the perturbation

    @property
    def invalid(self) -> list[EpisodeSummary]:
        return [e for e in self.episodes if e.invalid_reason]


def _robot_config(cfg: LabelConfig, meta: DatasetMeta) -> LabelConfig:
    """Fill the robot from the dataset's prowam metadata where the config names none."""
    if (
        cfg.robot.name
        or cfg.robot.urdf
        or cfg.robot.mjcf
        or (cfg.arms and all(a.name or a.urdf or a.mjcf for a in cfg.arms))
    ):
        return cfg
    root = meta.root
    meta_robot = meta.prowam.get("ingest", {}).get("robot", {})
    robot = dataclasses.replace(
        cfg.robot,
        name=meta_robot.get("name", "") or "",
        urdf=meta_robot.get("urdf", "") or "",
        ee_frame=cfg.robot.ee_frame or meta_robot.get("ee_frame", "") or "",
    )
    if not robot.name and not robot.urdf:
        raise DatasetError(
            f"{root}: no robot for forward kinematics; pass --robot NAME ({', '.join(robot_names())}) "
            "or --urdf FILE --ee-frame FRAME or --mjcf FILE --root-body BODY --ee-frame FRAME"
        )
    return dataclasses.replace(cfg, robot=robot)


def resolve_arms(cfg: LabelConfig, table: DatasetMeta) -> list[Arm]:
    state_key = cfg.robot.state_key
    if state_key not in table.features:
        raise DatasetError(
            f"{table.root}: no {state_key!r} feature (proprioception needed for FK; pass --state-key); "
            f"features: {', '.join(k for k in table.features if not k.startswith('observation.images'))}"
        )
    state_names = table.names(state_key)
    gripper = table.features.get(cfg.robot.gripper_key)
    gripper_dim = int(np.prod(gripper["shape"])) if gripper else 0
    specs = cfg.arms or (ArmSpec(),)
    arms = []
    for i, spec in enumerate(specs):
        robot = load_robot(
            spec.name or cfg.robot.name,
            spec.urdf or cfg.robot.urdf,
            spec.ee_frame or cfg.robot.ee_frame,
            mjcf=spec.mjcf or cfg.robot.mjcf,
            root_body=spec.root_body or cfg.robot.root_body,
        )
        joint_map = dict(spec.joint_map)
        absent = [j for j in (*spec.joints, *spec.joint_map) if j not in state_names]
        if absent:
            raise KinematicsError(
                f"arm {i}: {state_key} has no column{'s' if len(absent) > 1 else ''} {', '.join(absent)} "
                f"(its names: {', '.join(state_names)})"
            )
        if spec.joints:
            if len(spec.joints) > len(robot.joint_names):
                raise KinematicsError(
                    f"arm {i}: joints lists {len(spec.joints)} state names for {robot.name}'s "
                    f"{len(robot.joint_names)} joints"
                )
            joint_map.update(dict(zip(spec.joints, robot.joint_names, strict=False)))
        col = spec.gripper_index if spec.gripper_index is not None else i
        arms.append(
            Arm(
                robot=robot,
                q_index=robot.q_index(state_names, joint_map),
                base=base_pose(spec.base_xyz, spec.base_rpy),
                gripper_col=col if col < gripper_dim else None,
            )
        )
    return arms


@dataclass
class _EpisodeResult:
    pos: np.ndarray  # (T, A, 3) EE positions
    speed: np.ndarray  # (T, A)
    labels: EpisodeLabels
    summary: EpisodeSummary


@dataclass
class _GateWorker:
    """What one process needs to label episodes: the config, the arms and one Data per arm."""

    cfg: LabelConfig
    fps: int
    plots_dir: Path | None
    arms: list[Arm]
    datas: list[Any]
    gripper_present: bool


_WORKER: _GateWorker | None = None


def _init_worker(cfg: LabelConfig, info: DatasetMeta, plots_dir: Path | None) -> None:
    global _WORKER
    arms = resolve_arms(cfg, info)
    _WORKER = _GateWorker(
        cfg=cfg,
        fps=info.fps,
        plots_dir=plots_dir,
        arms=arms,
        datas=[arm.robot.model.createData() for arm in arms],  # one Data per arm, this worker only
        gripper_present=cfg.robot.gripper_key in info.features and any(a.gripper_col is not None for a in arms),
    )


def _label_one(rows: EpisodeRows) -> _EpisodeResult:
    """FK, anchors and gate target of one episode (in whichever process runs it)."""
    w = _WORKER
    assert w is not None, "_init_worker runs first"
    cfg, arms, t = w.cfg, w.arms, rows.frames
    gates = cfg.gates_for(rows.task)
    state = rows.columns[cfg.robot.state_key]
    state_valid = np.isfinite(state).all(axis=1)
    pos = np.stack(
        [
            ee_positions(a.robot, a.robot.q_from_state(state, a.q_index), a.base, d)
            for a, d in zip(arms, w.datas, strict=True)
        ],
        axis=1,
    )  # (T, A, 3)
    speed = np.stack([ee_speeds(pos[:, i], w.fps) for i in range(len(arms))], axis=1)  # (T, A)
    gripper = None
    if w.gripper_present:
        g = rows.columns[cfg.robot.gripper_key].reshape(t, -1)  # (T, G)
        gripper = np.stack(
            [g[:, a.gripper_col] if a.gripper_col is not None else np.full(t, np.nan) for a in arms],
            axis=1,
        )  # (T, A)
    labels = label_episode(gripper, pos[:, :, 2], speed, state_valid, gates)
    summary = _summarize(rows.episode_index, rows.task, labels)
    if w.plots_dir is not None:
        summary.plot = str(
            plot_timeline(
                w.plots_dir / f"episode_{rows.episode_index:06d}.png",
                f"episode {rows.episode_index}: {rows.task}",
                w.fps,
                labels,
                gripper,
                pos[:, :, 2],
                speed,
                gates.height_band_m,
            )
        )
    return _EpisodeResult(pos, speed, labels, summary)


def label_gates(
    root: Path, cfg: LabelConfig, plots_dir: Path | None = None, progress: bool = False, workers: int = 1
) -> GateReport:
    """Label every episode of ``root`` and write the ``prowam.*`` gate features into it.

    ``workers`` processes label episodes in parallel; the result is the same for any number.
    """
    root = Path(root)
    require_dataset(root)
    with exclusive_lock(root):
        ds = Dataset(root)  # the metadata, read once for the whole command
        info = ds.meta
        cfg = _robot_config(cfg, info)
        arms = resolve_arms(cfg, info)  # here first: a bad robot or state fails before any work
        n, n_arms = info.total_frames, len(arms)
        cols: dict[str, np.ndarray] = {
            EE_POS: np.full((n, 3 * n_arms), np.nan, dtype=np.float32),
            EE_SPEED: np.full((n, n_arms), np.nan, dtype=np.float32),
            **{k: np.zeros((n, 1), dtype=np.float32) for k in (ANCHOR_GRIPPER, ANCHOR_HEIGHT, ANCHOR_MOTION)},
            INTERACTION: np.zeros((n, 1), dtype=np.float32),
            GATE_TARGET: np.zeros((n, 1), dtype=np.float32),
            GATE_VALID: np.zeros((n, 1), dtype=np.float32),
        }
        report = GateReport()
        per_task: dict[str, dict[str, Any]] = {}
        episodes = ds.episodes([cfg.robot.state_key, cfg.robot.gripper_key])
        bar = tqdm(total=n, desc="Labeling", unit="frame", disable=not progress)
        try:
            for rows, res in map_ordered(_label_one, episodes, workers, _init_worker, (cfg, info, plots_dir)):
                per_task.setdefault(rows.task, dataclasses.asdict(cfg.gates_for(rows.task)))
                _store(cols, rows.start, rows.stop, res.pos, res.speed, res.labels)
                report.episodes.append(res.summary)
                bar.update(rows.frames)
        finally:
            bar.close()
        if cfg.gates.perturb_fraction > 0:
            y, flipped = perturb(
                cols[GATE_TARGET][:, 0], cols[GATE_VALID][:, 0] > 0, cfg.gates.perturb_fraction, cfg.gates.perturb_seed
            )
            cols[GATE_TARGET][:, 0] = y
            report.flipped = len(flipped)
        arm_names = [f"arm{i}" for i in range(n_arms)]
        infos = {
            EE_POS: feature_info(3 * n_arms, [f"{a}_{c}" for a in arm_names for c in "xyz"]),
            EE_SPEED: feature_info(n_arms, [f"{a}_speed" for a in arm_names]),
            ANCHOR_GRIPPER: feature_info(1, ["e_g"]),
            ANCHOR_HEIGHT: feature_info(1, ["e_h"]),
            ANCHOR_MOTION: feature_info(1, ["e_m"]),
            INTERACTION: feature_info(1, ["c"]),
            GATE_TARGET: feature_info(1, ["y_g"]),
            GATE_VALID: feature_info(1, ["valid"]),
        }
        provenance = {
            "prowam_version": __version__,
            "config": cfg.to_json(),
            "gates_per_task": per_task,
            "arms": [
                {
                    "robot": a.robot.name,
                    "urdf": str(a.robot.urdf_path),
                    "urdf_sha256": a.robot.urdf_sha256,
                    "root_body": a.robot.root_body,  # MJCF robots: "urdf" is the scene file
                    "ee_frame": a.robot.ee_frame,
                    "joints_fed": [int(i) for i in a.q_index],
                    "gripper_column": a.gripper_col,
                }
                for a in arms
            ],
            "perturbation": {
                "fraction": cfg.gates.perturb_fraction,
                "seed": cfg.gates.perturb_seed,
                "flipped": report.flipped,
            },
            "episodes": [
                dataclasses.asdict(e) | {"plot": Path(e.plot).name if e.plot else ""} for e in report.episodes
            ],
        }
        write_features(info, {k: (cols[k], infos[k]) for k in cols}, META_KEY, provenance)
    return report


def _store(
    cols: dict[str, np.ndarray], start: int, stop: int, pos: np.ndarray, speed: np.ndarray, labels: EpisodeLabels
) -> None:
    cols[EE_POS][start:stop] = pos.reshape(stop - start, -1)  # (T, A * 3)
    cols[EE_SPEED][start:stop] = speed
    cols[ANCHOR_GRIPPER][start:stop, 0] = labels.anchor_gripper
    cols[ANCHOR_HEIGHT][start:stop, 0] = labels.anchor_height
    cols[ANCHOR_MOTION][start:stop, 0] = labels.anchor_motion
    cols[INTERACTION][start:stop, 0] = labels.interaction
    cols[GATE_TARGET][start:stop, 0] = labels.gate_target
    cols[GATE_VALID][start:stop, 0] = labels.valid


def _summarize(ep: int, task: str, labels: EpisodeLabels) -> EpisodeSummary:
    valid = labels.valid
    return EpisodeSummary(
        episode_index=ep,
        task=task,
        frames=len(valid),
        valid_fraction=float(valid.mean()) if len(valid) else 0.0,
        interaction_fraction=float(labels.interaction.mean()) if len(valid) else 0.0,
        grasps=labels.grasps,
        releases=labels.releases,
        events=labels.events,
        motion_used=labels.motion_used,
        invalid_reason=labels.invalid_reason,
    )
