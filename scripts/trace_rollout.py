"""Trace closed-loop episodes step by step: where the grasps go wrong.

For each seed it rolls a stage-2 run (or, with ``--expert``, the scripted expert) out in
``prowam/PickPlace-v0``, ``prowam/RoundTrip-v0`` or ``prowam/Stack-v0`` and prints one line per
gripper event: the step, the command (close / open), the TCP-to-cube offset in the world frame
(dx, dy, dz, mm) of the cube the current leg moves, the cube held, and the stages latched so far.
A last line per episode counts the events: the expert has one close and one open per leg, so more
is the gripper chattering. With ``--csv`` every step's TCP, cube and command go to a file as well.
With ``--anchors`` (a run with the anchor head) it also prints how far each anchor the policy latched
from the episode's first frame lies from the expert's TCP at the same gripper event of the same scene
(the anchor's training target), in the table plane (mm), and their median and 90th percentile.

    .venv/bin/python scripts/trace_rollout.py runs/roundtrip/table/prowam/run \\
        --env prowam/RoundTrip-v0 --seeds 1000 1001 1003
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prowam_env.world import CUBE_SIZE, fk_tcp  # noqa: E402


@dataclass(frozen=True)
class GripperEvent:
    step: int
    close: bool  # the command went below the cube's width (True) or back above it
    cube: int  # the cube the current leg moves
    offset_mm: tuple[float, float, float]  # TCP - cube centre, world frame
    tcp: tuple[float, float, float]  # the TCP, world frame (m)
    held: int | None  # the cube held when the command changed
    stages: tuple[str, ...]  # latched so far


@dataclass
class EpisodeTrace:
    seed: int
    task: str
    events: list[GripperEvent] = field(default_factory=list)
    rows: list[list[Any]] = field(default_factory=list)  # per step: seed, step, TCP xyz, cube xyz, width command, held
    success: bool = False
    stages: tuple[str, ...] = ()
    steps: int = 0


def _leg_cube(env: Any, latched: list[bool]) -> int:
    """The cube the current (first unfinished) leg moves; the pick-and-place has one."""
    legs = getattr(getattr(env, "scene", None), "legs", None)
    if not legs:
        return 0
    return legs[min(sum(latched) // 3, len(legs) - 1)].cube


def _cube_xyz(env: Any, i: int) -> np.ndarray:
    cubes = getattr(env, "_cubes", None)  # the multi-step envs
    pose = cubes[i] if cubes is not None else env._oMcube  # the pick-and-place's one cube
    return np.asarray(pose.translation, dtype=float).copy()


def _held(env: Any) -> int | None:
    held = getattr(env, "_held", None)
    if isinstance(held, bool | np.bool_):  # the pick-and-place: held or not
        return 0 if held else None
    return held


def trace_episode(env: Any, policy: Any, seed: int) -> EpisodeTrace:
    """Roll ``policy`` (``reset()``, ``act(obs, instruction)`` -> chunk) out in the unwrapped env
    from ``env.reset(seed=seed)``, executing each chunk's first action, as ``prowam eval`` does."""
    obs, info = env.reset(seed=seed)
    policy.reset()
    out = EpisodeTrace(seed, env.task)
    closed, done = False, False
    while not done:
        a = np.asarray(policy.act(obs, out.task))[0]
        latched = list(info["stages"].values())
        i = _leg_cube(env, latched)
        tcp = fk_tcp(env.model, env._data, env._q).translation.copy()
        cube = _cube_xyz(env, i)
        close = bool(a[7] < CUBE_SIZE)
        if close != closed:
            d = tuple(float(x) for x in 1000.0 * (tcp - cube))
            done_stages = tuple(n for n, v in info["stages"].items() if v)
            out.events.append(
                GripperEvent(env.steps, close, i, d, tuple(tcp.tolist()), _held(env), done_stages)  # type: ignore[arg-type]
            )
            closed = close
        out.rows.append([seed, env.steps, *tcp.tolist(), *cube.tolist(), float(a[7]), _held(env)])
        obs, _, terminated, truncated, info = env.step(a)
        done = terminated or truncated
    out.success = bool(info.get("is_success", False))
    out.stages = tuple(n for n, v in info["stages"].items() if v)
    out.steps = env.steps
    return out


def format_trace(tr: EpisodeTrace) -> list[str]:
    lines = [f"seed {tr.seed}: {tr.task}"]
    for e in tr.events:
        dx, dy, dz = e.offset_mm
        lines.append(
            f"  step {e.step:3d} {'close' if e.close else 'open '} cube {e.cube}: d = ({dx:+6.1f}, {dy:+6.1f}, "
            f"{dz:+6.1f}) mm, |d| {np.linalg.norm(e.offset_mm):5.1f}, held {e.held}, stages {list(e.stages)}"
        )
    closes = sum(e.close for e in tr.events)
    lines.append(
        f"  end at step {tr.steps}: success {tr.success}, stages {list(tr.stages)}; "
        f"{closes} close and {len(tr.events) - closes} open commands"
    )
    return lines


def anchor_errors_mm(policy: Any, expert: EpisodeTrace) -> list[float]:
    """The xy distance (mm) from each anchor ``policy`` latched in its last episode's first frame (its
    back-projection on the anchor's plane) to the expert's TCP at the same gripper event of that scene."""
    import torch

    from prowam_model.wam.anchors import backproject

    wam = policy.model.wam
    if getattr(policy, "_anchor_uv", None) is None:
        raise ValueError("--anchors: the run has no anchor head, or its policy does not latch the first frame's")
    with torch.no_grad():
        world = backproject(policy._anchor_uv, wam.cfg.camera, wam.anchor_height)[0].cpu().numpy()  # (K, 3)
    n = min(len(world), len(expert.events))
    return [float(1000.0 * np.linalg.norm(world[k, :2] - np.asarray(expert.events[k].tcp[:2]))) for k in range(n)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, nargs="?", help="a stage-2 run directory (omit with --expert)")
    p.add_argument("--expert", action="store_true", help="trace the scripted expert instead of a run")
    p.add_argument("--env", default="prowam/RoundTrip-v0")
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    p.add_argument("--n-action-steps", type=int, default=None, help="a run's actions executed per chunk")
    p.add_argument("--gripper-min-hold", type=int, default=0, help="a run's gripper hold (prowam eval's option)")
    p.add_argument("--anchors", action="store_true", help="a run's latched anchors against the expert's events")
    p.add_argument("--csv", type=Path, default=None, help="every step's TCP, cube and command")
    args = p.parse_args(argv)
    if (args.run is None) == (not args.expert):
        p.error("give a run directory or --expert (not both)")
    if args.anchors and args.expert:
        p.error("--anchors compares a run's anchors with the expert's: give a run")

    from prowam_model.wam.closed_loop import make_env

    env = make_env(args.env, {}).unwrapped
    if args.expert:
        from prowam_env import ScriptedExpert

        policy: Any = ScriptedExpert(env)
    else:
        from prowam_model.wam.policy import ProWAMPolicy

        policy = ProWAMPolicy.from_run(
            args.run, n_action_steps=args.n_action_steps, seed=args.seeds[0], gripper_min_hold=args.gripper_min_hold
        )
    rows: list[list[Any]] = []
    errors: list[list[float]] = []
    for seed in args.seeds:
        tr = trace_episode(env, policy, seed)
        print("\n".join(format_trace(tr)), flush=True)
        rows += tr.rows
        if args.anchors:
            from prowam_env import ScriptedExpert

            errors.append(anchor_errors_mm(policy, trace_episode(env, ScriptedExpert(env), seed)))
            print("  anchors vs the expert's events: " + ", ".join(f"{e:.1f}" for e in errors[-1]) + " mm")
    if errors:
        for k in range(min(len(e) for e in errors)):
            e = np.array([row[k] for row in errors])
            print(f"anchor {k + 1}: median {np.median(e):.1f} mm, 90% {np.percentile(e, 90):.1f} mm ({len(e)} scenes)")
    if args.csv is not None:
        with args.csv.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["seed", "step", "tcp_x", "tcp_y", "tcp_z", "cube_x", "cube_y", "cube_z", "width_cmd", "held"])
            w.writerows(rows)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
