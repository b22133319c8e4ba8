"""Record Meta-World v3 demonstrations as a robot would log them: one MCAP file per episode.

Steps LeRobot's own ``MetaworldEnv`` (so every frame is rendered exactly as ``lerobot-eval
--env.type=metaworld`` renders it: the ``corner2`` camera with LeRobot's position, the flip, the
size) with Meta-World's scripted expert acting on the underlying env's 39-d state, and writes:

| topic | type | what |
| --- | --- | --- |
| ``/camera/image/compressed`` | ``sensor_msgs/msg/CompressedImage`` | the evaluator's ``pixels`` (JPEG) |
| ``/agent_pos`` | ``std_msgs/msg/Float64MultiArray`` | the evaluator's ``agent_pos`` (hand xyz, finger gap) |
| ``/joint_states`` | ``sensor_msgs/msg/JointState`` | the Sawyer's 7 arm joints and 2 fingers (MuJoCo ``qpos``) |
| ``/action`` | ``std_msgs/msg/Float64MultiArray`` | the 4-d action sent at this step (xyz delta, gripper effort) |
| ``/gripper/command`` | ``std_msgs/msg/Float64MultiArray`` | the action's gripper effort, for ``label-gates`` |
| ``/instruction`` | ``std_msgs/msg/String`` | LeRobot's task description, at t = 0 and every second |

Every message of step k is stamped k / 80 s after the episode's start (Meta-World's 80 Hz
control). The MCAP metadata record ``episode`` holds the task, the reset seed and the step count.
Only successful demonstrations are kept; seeds run upward from ``--seed`` until ``--episodes``
succeed, and the summary says how many the expert failed. A rerun into the same folder goes on
where the last one stopped (``record_progress.json`` lists each seed's outcome), so ``--episodes``
can grow between runs. ``configs/metaworld/mapping.toml`` ingests the files.

    MUJOCO_GL=egl .venv/bin/python scripts/record_metaworld.py --task pick-place-v3 --episodes 50 \\
        --seed 0 --out runs/metaworld/logs/pick-place-v3
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from prowam_data.readers.logwriter import LogMessage, f64_array, header, write_log  # noqa: E402

FPS = 80  # Meta-World's control rate
STEP_NS = 1_000_000_000 // FPS
JOINTS = (*(f"right_j{i}" for i in range(7)), "r_close", "l_close")  # the Sawyer's, MuJoCo names
TOPICS = {
    "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/agent_pos": "std_msgs/msg/Float64MultiArray",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/action": "std_msgs/msg/Float64MultiArray",
    "/gripper/command": "std_msgs/msg/Float64MultiArray",
    "/instruction": "std_msgs/msg/String",
}
START_NS = 1_700_000_000 * 1_000_000_000  # a wall-clock-like origin, as a robot's log would have


class RecordError(RuntimeError):
    """A task the recorder cannot run (unknown name, an expert that never succeeds)."""


def make_env(task: str) -> Any:
    """LeRobot's ``MetaworldEnv`` with the evaluator's observation (``pixels_agent_pos``)."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv

    if task not in TASK_DESCRIPTIONS:
        known = ", ".join(sorted(TASK_DESCRIPTIONS))
        raise RecordError(f"unknown Meta-World task {task!r}; LeRobot knows: {known}")
    return MetaworldEnv(task=task, obs_type="pixels_agent_pos")


def joint_positions(env: Any) -> list[float]:
    """The Sawyer's joint positions, in ``JOINTS`` order, from the underlying MuJoCo state."""
    import mujoco

    inner = env._env
    ids = [mujoco.mj_name2id(inner.model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in JOINTS]
    return [float(inner.data.qpos[inner.model.jnt_qposadr[j]]) for j in ids]


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])  # fmt: skip
    if not ok:
        raise RecordError("JPEG encoding failed")
    return buf.tobytes()


def record_episode(env: Any, seed: int, max_steps: int, quality: int) -> tuple[list[LogMessage], bool, int]:
    """One expert episode from reset seed ``seed``: its messages, whether it succeeded, its step count."""
    obs, _ = env.reset(seed=seed)
    instruction = env.task_description
    recs: list[LogMessage] = []
    success = False
    k = 0
    for k in range(max_steps):
        t = START_NS + seed * 10**12 + k * STEP_NS  # episodes never overlap in time
        raw = env._env._get_obs()  # the expert's 39-d state (hand, fingers, object and goal poses)
        action = np.clip(np.asarray(env.expert_policy.get_action(raw), dtype=np.float32), -1.0, 1.0)
        image = {"header": header(t, "corner2"), "format": "jpeg", "data": encode_jpeg(obs["pixels"], quality)}
        joints = {"header": header(t), "name": list(JOINTS), "position": joint_positions(env), "velocity": [],
                  "effort": []}  # fmt: skip
        recs += [
            LogMessage(t, "/camera/image/compressed", image, k),
            LogMessage(t, "/agent_pos", f64_array(obs["agent_pos"]), k),
            LogMessage(t, "/joint_states", joints, k),
            LogMessage(t, "/action", f64_array(action), k),
            LogMessage(t, "/gripper/command", f64_array([action[3]]), k),
        ]
        if k % FPS == 0:
            recs.append(LogMessage(t, "/instruction", {"data": instruction}, k // FPS))
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("is_success"):
            success = True
            break
        if terminated or truncated:
            break
    return recs, success, k + 1


LEDGER = "record_progress.json"


def load_ledger(out: Path, task: str, first_seed: int) -> dict[int, int | None]:
    """Seeds a previous run into ``out`` decided: seed -> steps of a kept episode, None for a failure."""
    path = out / LEDGER
    if not path.is_file():
        return {}
    ledger = json.loads(path.read_text())
    if (ledger["task"], ledger["first_seed"]) != (task, first_seed):
        raise RecordError(
            f"{path}: recorded task {ledger['task']!r} from seed {ledger['first_seed']}, asked for {task!r} from "
            f"seed {first_seed}; use another --out"
        )
    outcomes = {int(s): v for s, v in ledger["outcomes"].items()}
    missing = [s for s, v in outcomes.items() if v is not None and not (out / f"{task}_seed{s:05d}.mcap").is_file()]
    for s in missing:  # a kept log deleted since: record that seed again
        del outcomes[s]
    return outcomes


def save_ledger(out: Path, task: str, first_seed: int, outcomes: dict[int, int | None]) -> None:
    tmp = out / (LEDGER + ".tmp")
    tmp.write_text(json.dumps({"task": task, "first_seed": first_seed, "outcomes": outcomes}, indent=1) + "\n")
    tmp.replace(out / LEDGER)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="Meta-World v3 task, e.g. pick-place-v3")
    p.add_argument("--episodes", type=int, default=50, help="successful demonstrations to keep")
    p.add_argument("--seed", type=int, default=0, help="first reset seed; later ones count up")
    p.add_argument("--out", type=Path, required=True, help="folder for the MCAP files")
    p.add_argument("--max-steps", type=int, default=500, help="steps before an episode counts as failed")
    p.add_argument("--max-failures", type=int, default=0, help="stop after this many failures (0: 2 x episodes)")
    p.add_argument("--jpeg-quality", type=int, default=90)
    args = p.parse_args(argv)
    try:
        outcomes = load_ledger(args.out, args.task, args.seed)
        env = make_env(args.task)
    except RecordError as err:
        print(f"record_metaworld: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    max_failures = args.max_failures or 2 * args.episodes
    seed = args.seed
    start = time.perf_counter()
    while sum(v is not None for v in outcomes.values()) < args.episodes:
        if seed not in outcomes:  # seeds a previous run decided are not recorded again
            recs, success, steps = record_episode(env, seed, args.max_steps, args.jpeg_quality)
            if success:
                meta = {"episode": json.dumps({"task": args.task, "seed": seed, "steps": steps, "success": True})}
                path = args.out / f"{args.task}_seed{seed:05d}.mcap"
                part = path.with_suffix(".mcap.part")  # a killed write leaves no truncated log behind
                write_log(part, "mcap", TOPICS, recs, metadata=meta)
                part.replace(path)
            outcomes[seed] = steps if success else None
            save_ledger(args.out, args.task, args.seed, outcomes)
        failed = [s for s, v in outcomes.items() if v is None]
        kept = len(outcomes) - len(failed)
        if len(failed) >= max_failures:
            print(f"record_metaworld: {args.task}: the expert failed {len(failed)} seeds "
                  f"({failed[:10]}...), {kept} kept; stopping", file=sys.stderr)  # fmt: skip
            env.close()
            return 1
        seed += 1
        print(f"\r{args.task}: {kept}/{args.episodes} kept, {len(failed)} failed", end="", file=sys.stderr)
    env.close()
    print(file=sys.stderr)
    failed = [s for s, v in outcomes.items() if v is None]
    lengths = [v for v in outcomes.values() if v is not None]
    summary = {
        "task": args.task, "kept": len(lengths), "expert_failed": len(failed), "failed_seeds": failed,
        "seeds": [args.seed, max(outcomes)], "steps_min": min(lengths), "steps_max": max(lengths),
        "wall_s_this_run": round(time.perf_counter() - start, 1),
    }  # fmt: skip
    (args.out / "record_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
