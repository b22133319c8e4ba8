"""The multi-step tasks of the sample world: their scenes, timings and demonstration plans.

Same robot, camera, renderer, gripper and cube as :mod:`prowam_env.world` (the pick-and-place
sample), with more objects and a chain of pick-and-place *legs*. Both the generator
(``sample_data/generate.py --task ...``) and :class:`prowam_env.multi_step.MultiStepEnv` draw
scenes here, so a logged episode and the env's reset under the same seed and index agree.

- ``roundtrip`` (``prowam/RoundTrip-v0``): one cube resting at the centre of plate A, a second
  plate B. "move the red cube to the green plate and then back to the blue plate": carry it to B,
  then back to A, placed with its first yaw, and retreat to the very pose from which the first
  grasp started. The first and last frames therefore look alike, and what to do next (grasp or
  stay) depends on the history, not on the frame.
- ``stack`` (``prowam/Stack-v0``): one plate and two cubes on the table. "put the red cube on the
  blue plate and then the yellow cube on the red cube": the same pick-and-place twice, the order
  named by the instruction.

Every leg draws its own speeds (approach, transport) and pauses (before the leg, above the cube),
so neither time nor a frame counter tells the stage; a pause of at least ``PAUSE_S_RANGE[0]``
before every leg after the first keeps the transit between two interactions longer than the
gate's two 20-frame windows (2.7 s at 15 fps). Each episode ends with a rest of
``REST_S_RANGE`` seconds at the last retreat pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from prowam_env.world import (
    CUBE_SIZE,
    CUBE_YAW_RANGE,
    HOVER_HEIGHT,
    MIN_CUBE_PLATE_DISTANCE,
    MOVE_S_RANGE,
    PALETTE_NAMES,
    PLATE_HEIGHT,
    PLATE_YAW_RANGE,
    Q_READY,
    Q_START_NOISE,
    WORKSPACE_X,
    WORKSPACE_Y,
    Plan,
    Waypoint,
    fk_tcp,
    ticks,
    topdown,
)

TASKS = ("roundtrip", "stack")
TASK_SEED_KEY = {"roundtrip": 1, "stack": 2}  # third SeedSequence word (the pick-and-place uses 0)
# Wider than the pick-and-place's ranges, so that time does not tell the stage (the probe on
# t / mean training length: 0.67 on the round trip, 0.62 on the stack; scripts/progress_probe.py --plans)
PAUSE_S_RANGE = (0.5, 4.0)  # wait before a leg after the first (before its approach), s
FIRST_PAUSE_S_RANGE = (0.0, 3.0)  # wait before the first leg, s
REST_S_RANGE = (1.2, 3.0)  # still at the last retreat pose at the end, s
HOVER_S_RANGE = (0.2, 1.5)  # still above the cube before the grasp, s
SPEED_RANGE = (0.15, 0.45)  # mean Cartesian speed of each approach and transport, m/s
N_LEGS = 2  # legs of every task here: stages grasp_k, transport_k, place_k for k = 1, 2, then rest


@dataclass(frozen=True)
class Leg:
    """One pick-and-place: ``cube`` (index into the scene's cubes) onto plate ``target`` or, with
    ``onto_cube``, onto the cube ``target``; the TCP yaw at the place is ``place_yaw``."""

    cube: int
    target: int
    onto_cube: bool
    place_yaw: float  # rad


@dataclass(frozen=True, eq=False)
class TaskScene:
    """The initial state of one multi-step episode and its legs."""

    task: str
    cube_colors: tuple[str, ...]
    cube_xy: np.ndarray  # (N, 2) cube centres, m
    cube_yaw: np.ndarray  # (N,) rad
    cube_on_plate: tuple[int, ...]  # (N,) plate each cube starts on, -1 = the table
    plate_colors: tuple[str, ...]
    plate_xy: np.ndarray  # (M, 2) plate centres, m
    legs: tuple[Leg, ...]
    q_start: np.ndarray  # (7,) initial arm joints, rad; the gripper starts open

    @property
    def instruction(self) -> str:
        if self.task == "roundtrip":
            cube, (a, b) = self.cube_colors[0], self.plate_colors
            return f"move the {cube} cube to the {b} plate and then back to the {a} plate"
        (c1, c2), (plate,) = self.cube_colors, self.plate_colors
        return f"put the {c1} cube on the {plate} plate and then the {c2} cube on the {c1} cube"

    def cube_poses(self) -> list[pin.SE3]:
        """Initial cube placements (resting on their plate or the table)."""
        return [
            pin.SE3(
                pin.rpy.rpyToMatrix(0.0, 0.0, float(yaw)),
                np.array([*xy, (PLATE_HEIGHT if plate >= 0 else 0.0) + CUBE_SIZE / 2]),
            )
            for xy, yaw, plate in zip(self.cube_xy, self.cube_yaw, self.cube_on_plate, strict=True)
        ]

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "cube_colors": list(self.cube_colors),
            "cube_xy": self.cube_xy.tolist(),
            "cube_yaw": self.cube_yaw.tolist(),
            "cube_on_plate": list(self.cube_on_plate),
            "plate_colors": list(self.plate_colors),
            "plate_xy": self.plate_xy.tolist(),
            "legs": [
                {"cube": leg.cube, "target": leg.target, "onto_cube": leg.onto_cube, "place_yaw": leg.place_yaw}
                for leg in self.legs
            ],
            "q_start": self.q_start.tolist(),
        }


@dataclass(frozen=True)
class LegTiming:
    """One leg's random timing: each move's speed and duration and the pauses, drawn per leg."""

    pause_s: float  # still before the leg
    approach_speed: float  # mean Cartesian speed to the pre-grasp pose, m/s
    hover_s: float  # still above the cube
    grasp_s: float
    lift_s: float
    transport_speed: float  # mean Cartesian speed to above the target, m/s
    place_s: float
    retreat_s: float


@dataclass(frozen=True)
class TaskTiming:
    legs: tuple[LegTiming, ...]
    rest_s: float  # still at the end


def _colours(seed: int, index: int, task: str) -> tuple[str, str, str]:
    """Three distinct palette colours for episode ``index``: all ordered triples, shuffled once per seed."""
    triples = [(a, b, c) for a in PALETTE_NAMES for b in PALETTE_NAMES for c in PALETTE_NAMES if len({a, b, c}) == 3]
    order = np.random.default_rng(np.random.SeedSequence([seed, TASK_SEED_KEY[task]])).permutation(len(triples))
    return triples[int(order[index % len(triples)])]


def _points_apart(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` object centres in the workspace, pairwise at least MIN_CUBE_PLATE_DISTANCE apart (rejection)."""
    while True:
        xy = np.column_stack([rng.uniform(*WORKSPACE_X, n), rng.uniform(*WORKSPACE_Y, n)])
        gaps = [np.linalg.norm(xy[i] - xy[j]) for i in range(n) for j in range(i + 1, n)]
        if min(gaps) >= MIN_CUBE_PLATE_DISTANCE:
            return xy


def _leg_timing(rng: np.random.Generator, first: bool) -> LegTiming:
    pause = float(rng.uniform(*(FIRST_PAUSE_S_RANGE if first else PAUSE_S_RANGE)))
    approach = float(rng.uniform(*SPEED_RANGE))
    hover = float(rng.uniform(*HOVER_S_RANGE))
    grasp, lift = (float(rng.uniform(*MOVE_S_RANGE)) for _ in range(2))
    transport = float(rng.uniform(*SPEED_RANGE))
    place, retreat = (float(rng.uniform(*MOVE_S_RANGE)) for _ in range(2))
    return LegTiming(pause, approach, hover, grasp, lift, transport, place, retreat)


def draw_task_episode(task: str, seed: int, index: int) -> tuple[TaskScene, TaskTiming]:
    """Scene and timing of episode ``index`` of ``task`` under ``seed`` (deterministic; a different
    stream from the pick-and-place's episodes of the same seed and index)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; the multi-step tasks are {list(TASKS)}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, TASK_SEED_KEY[task]]))
    colours = _colours(seed, index, task)
    q_start = Q_READY + rng.uniform(-Q_START_NOISE, Q_START_NOISE, 7)
    if task == "roundtrip":
        plate_xy = _points_apart(rng, 2)
        cube_yaw = float(rng.uniform(*CUBE_YAW_RANGE))
        to_b = float(rng.uniform(*PLATE_YAW_RANGE))
        scene = TaskScene(
            task,
            cube_colors=(colours[0],),
            cube_xy=plate_xy[:1].copy(),
            cube_yaw=np.array([cube_yaw]),
            cube_on_plate=(0,),
            plate_colors=(colours[1], colours[2]),
            plate_xy=plate_xy,
            # back onto A with the first yaw: the last retreat pose is the first pre-grasp pose
            legs=(Leg(0, 1, False, to_b), Leg(0, 0, False, cube_yaw)),
            q_start=q_start,
        )
    else:
        xy = _points_apart(rng, 3)  # plate, first cube, second cube
        yaws = rng.uniform(*CUBE_YAW_RANGE, 2)
        on_plate = float(rng.uniform(*PLATE_YAW_RANGE))
        scene = TaskScene(
            task,
            cube_colors=(colours[0], colours[1]),
            cube_xy=xy[1:].copy(),
            cube_yaw=yaws,
            cube_on_plate=(-1, -1),
            plate_colors=(colours[2],),
            plate_xy=xy[:1].copy(),
            legs=(Leg(0, 0, False, on_plate), Leg(1, 0, True, on_plate)),  # the second aligned with the first
            q_start=q_start,
        )
    timing = TaskTiming(
        tuple(_leg_timing(rng, k == 0) for k in range(len(scene.legs))), float(rng.uniform(*REST_S_RANGE))
    )
    return scene, timing


def plan_task(
    model: pin.Model, data: pin.Data, scene: TaskScene, timing: TaskTiming, duration_scale: float = 1.0
) -> Plan:
    """The TCP waypoint schedule of all legs. Per leg k (1-based): pause_k, pre_grasp_k, hover_k,
    grasp_k (the gripper closes here), closed_k, lift_k, above_k, place_k (opens here), released_k,
    retreat_k; then rest (the last). The cube keeps its pose relative to the TCP while held, so a
    cube grasped at TCP yaw = its yaw ends with the place yaw."""
    q9 = np.concatenate([scene.q_start, [0.04, 0.04]])
    oM = fk_tcp(model, data, q9)
    s = duration_scale
    cube_pos = [p.translation.copy() for p in scene.cube_poses()]
    cube_yaw = [float(y) for y in scene.cube_yaw]
    segments: list[tuple[str, int, pin.SE3]] = [("settle", ticks(0.2, s), oM)]
    closed: list[tuple[int, int]] = []
    tick = segments[0][1]
    for k, (leg, tm) in enumerate(zip(scene.legs, timing.legs, strict=True), start=1):
        z_grasp = float(cube_pos[leg.cube][2])
        p_pre = np.array([*cube_pos[leg.cube][:2], z_grasp + HOVER_HEIGHT])
        p_grasp = np.array([*cube_pos[leg.cube][:2], z_grasp])
        if leg.onto_cube:
            target_xy, top = cube_pos[leg.target][:2], float(cube_pos[leg.target][2]) + CUBE_SIZE / 2
        else:
            target_xy, top = scene.plate_xy[leg.target], PLATE_HEIGHT
        p_place = np.array([*target_xy, top + CUBE_SIZE / 2])
        p_above = p_place + [0.0, 0.0, HOVER_HEIGHT]
        grasp_yaw = cube_yaw[leg.cube]
        d_reach = float(np.linalg.norm(p_pre - oM.translation))
        d_transport = float(np.linalg.norm(p_above - p_pre))
        leg_segments = [
            (f"pause_{k}", ticks(tm.pause_s, s, minimum_s=0.1), oM),
            (f"pre_grasp_{k}", ticks(max(1.2, d_reach / tm.approach_speed), s), topdown(p_pre, grasp_yaw)),
            (f"hover_{k}", ticks(tm.hover_s, s), topdown(p_pre, grasp_yaw)),
            (f"grasp_{k}", ticks(tm.grasp_s, s), topdown(p_grasp, grasp_yaw)),
            (f"closed_{k}", ticks(0.5), topdown(p_grasp, grasp_yaw)),
            (f"lift_{k}", ticks(tm.lift_s, s), topdown(p_pre, grasp_yaw)),
            (f"above_{k}", ticks(max(1.0, d_transport / tm.transport_speed), s), topdown(p_above, leg.place_yaw)),
            (f"place_{k}", ticks(tm.place_s, s), topdown(p_place, leg.place_yaw)),
            (f"released_{k}", ticks(0.4), topdown(p_place, leg.place_yaw)),
            (f"retreat_{k}", ticks(tm.retreat_s, s), topdown(p_above, leg.place_yaw)),
        ]
        t = tick
        marks = {}
        for name, n, _ in leg_segments:
            t += n
            marks[name.rsplit("_", 1)[0]] = t
        closed.append((marks["grasp"], marks["place"]))
        tick = t
        segments += leg_segments
        oM = leg_segments[-1][2]
        cube_pos[leg.cube] = p_place.copy()
        cube_yaw[leg.cube] = leg.place_yaw
    segments.append(("rest", ticks(timing.rest_s, s), oM))
    waypoints = [Waypoint("start", 0, segments[0][2])]
    tick = 0
    for name, n, pose in segments:
        tick += n
        waypoints.append(Waypoint(name, tick, pose))
    return Plan(waypoints, closed, waypoints[-1].tick)
