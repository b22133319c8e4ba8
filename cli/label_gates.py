"""``prowam label-gates DATASET_DIR``: interaction-anchor weak labels for HPIM's global gate.

Usage examples:
    prowam label-gates runs/sample/dataset --config sample_data/labels.toml
    prowam label-gates other_lerobot_dataset --robot so101 --state-key observation.state --gripper-key ""
    prowam label-gates ds --urdf my_arm.urdf --ee-frame tool0 --joint-names j1,j2,j3,j4,j5,j6
    prowam label-gates big_dataset --workers 8 --no-plots     # episodes in 8 processes
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from prowam_cli._common import EXIT_OK, fail
from prowam_data.dataset import DatasetError
from prowam_data.fsutil import LockedError
from prowam_data.kinematics import KinematicsError
from prowam_data.labels import GateConfig, LabelConfigError, label_gates, load_label_config
from prowam_data.labels.config import ArmSpec, LabelConfig

HELP = "interaction-anchor weak labels (gripper, FK height/speed cues) -> prowam.gate_target"

# CLI flags for the most used gate parameters: (flag, field, type)
GATE_FLAGS = (
    ("--d-pre", "d_pre", int),
    ("--d-post", "d_post", int),
    ("--max-gap", "max_gap_frames", int),
    ("--min-segment", "min_segment_frames", int),
    ("--motion", "motion", str),
    ("--expected-grasps", "expected_grasps", int),
    ("--perturb", "perturb_fraction", float),
    ("--perturb-seed", "perturb_seed", int),
)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    defaults = GateConfig()
    p = subparsers.add_parser(
        "label-gates",
        help=HELP,
        description=f"{HELP}.\n\n"
        + __doc__.split("\n\n", 1)[1]
        + "\nEvery rule's default (GateConfig; [gates] in --config, [[task]] tables override per task):\n"
        + "\n".join(f"  {f.name} = {getattr(defaults, f.name)!r}" for f in dataclasses.fields(GateConfig)),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", type=Path, metavar="DATASET_DIR")
    p.add_argument("--config", type=Path, help="label TOML ([robot], [[arm]], [gates], [[task]] overrides)")
    p.add_argument("--robot", default="", help="example-robot-data robot name (default: from the dataset metadata)")
    p.add_argument("--urdf", default="", help="a URDF instead of a registered robot")
    p.add_argument("--mjcf", default="", help="an MJCF scene file (MuJoCo XML) instead; needs --root-body")
    p.add_argument("--root-body", default="", help="with --mjcf: the body whose subtree is the robot")
    p.add_argument("--ee-frame", default="", help="end-effector frame of the robot/URDF (an MJCF body or site)")
    p.add_argument("--state-key", default="", help="proprioception feature (default observation.state)")
    p.add_argument("--joint-names", default="", help="comma-separated state names feeding the model joints, in order")
    p.add_argument("--gripper-key", default=None, help='gripper feature (default observation.gripper; "" for none)')
    for flag, name, kind in GATE_FLAGS:
        p.add_argument(flag, type=kind, default=None, help=f"{name} (default {getattr(defaults, name)!r})")
    p.add_argument("--height-band", type=float, nargs=2, metavar=("LOW_M", "HIGH_M"), help="EE height band (m)")
    p.add_argument("--plots", type=Path, help="timeline PNG folder (default: DATASET_DIR.gate_plots next to it)")
    p.add_argument("--no-plots", action="store_true", help="no PNG timelines")
    p.add_argument(
        "--workers", type=int, default=1, metavar="N", help="episodes labeled in parallel (default 1; same labels)"
    )
    p.set_defaults(run=run)


def _with_flags(cfg: LabelConfig, args: argparse.Namespace) -> LabelConfig:
    robot = cfg.robot
    for field, value in (
        ("name", args.robot),
        ("urdf", args.urdf),
        ("mjcf", args.mjcf),
        ("root_body", args.root_body),
        ("ee_frame", args.ee_frame),
        ("state_key", args.state_key),
    ):
        if value:
            robot = dataclasses.replace(robot, **{field: value})
    if args.gripper_key is not None:
        robot = dataclasses.replace(robot, gripper_key=args.gripper_key)
    gate_over = {name: getattr(args, flag[2:].replace("-", "_")) for flag, name, _ in GATE_FLAGS}
    gate_over = {k: v for k, v in gate_over.items() if v is not None}
    if args.height_band:
        gate_over["height_band_m"] = tuple(args.height_band)
    gates = dataclasses.replace(cfg.gates, **gate_over)
    arms = cfg.arms
    if args.joint_names:
        arms = (ArmSpec(joints=tuple(n.strip() for n in args.joint_names.split(",") if n.strip())),)
    return dataclasses.replace(cfg, robot=robot, gates=gates, arms=arms)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = _with_flags(load_label_config(args.config), args)
        plots = None if args.no_plots else (args.plots or args.dataset.parent / f"{args.dataset.name}.gate_plots")
        report = label_gates(args.dataset, cfg, plots, progress=sys.stderr.isatty(), workers=args.workers)
    except (DatasetError, LabelConfigError, LockedError) as err:
        return fail(str(err))
    except KinematicsError as err:
        return fail(f"{args.dataset}: {err}")
    except ValueError as err:  # a flag value rejected by GateConfig's checks
        return fail(f"{args.dataset}: {err}")
    rows = report.episodes
    print(
        f"labeled {args.dataset}: {len(rows)} episodes, {sum(r.frames for r in rows)} frames"
        + (f", {report.flipped} labels flipped by --perturb" if report.flipped else "")
    )
    print(
        f"{'episode':>7}  {'frames':>6}  {'valid':>5}  {'interact':>8}  {'grasps':>6}  {'events':>6}  "
        f"{'motion':>6}  task"
    )
    for r in rows:
        print(
            f"{r.episode_index:>7}  {r.frames:>6}  {r.valid_fraction:>5.2f}  {r.interaction_fraction:>8.2f}  "
            f"{r.grasps:>6}  {r.events:>6}  {'yes' if r.motion_used else 'no':>6}  {r.task}"
        )
    frames = sum(r.frames for r in rows) or 1
    print(
        f"overall: valid {sum(r.valid_fraction * r.frames for r in rows) / frames:.2f}, "
        f"interaction {sum(r.interaction_fraction * r.frames for r in rows) / frames:.2f}, "
        f"{sum(r.events for r in rows) / max(len(rows), 1):.1f} events per episode"
    )
    for r in report.invalid:
        print(f"invalid episode {r.episode_index}: {r.invalid_reason}")
    if rows and rows[0].plot:
        print(f"timelines: {Path(rows[0].plot).parent}")
    return EXIT_OK
