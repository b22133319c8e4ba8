"""The shared world: the generator uses it, and its scene distribution is the generator's."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from prowam_env import world

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data"


def test_generator_imports_the_shared_world(gen: ModuleType) -> None:
    # One world: the generator's planner, renderer and constants are the package's objects
    for name in ("render", "plan_waypoints", "draw_episode", "tcp_path", "solve_ik", "Waypoint", "load_panda"):
        assert getattr(gen, name) is getattr(world, name), name
    assert gen.CAMERA_RATE_HZ == world.FPS


def test_draw_episode_reproduces_the_committed_scenes() -> None:
    gt = json.loads((SAMPLE / "ground_truth.json").read_text())
    assert len(gt["episodes"]) == 40
    for ep in gt["episodes"]:
        scene, _ = world.draw_episode(gt["seed"], ep["index"])
        assert (scene.cube_color, scene.plate_color) == (ep["cube_color"], ep["plate_color"])
        assert scene.instruction == ep["instruction"]
        np.testing.assert_allclose([*scene.cube_xy, world.CUBE_SIZE / 2], ep["cube_position"], atol=1e-6)
        np.testing.assert_allclose([*scene.plate_xy, world.PLATE_HEIGHT], ep["plate_position"], atol=1e-6)
        assert scene.cube_yaw == pytest.approx(ep["cube_yaw"], abs=1e-6)
        np.testing.assert_allclose(scene.q_start, ep["q_start"], atol=1e-6)


def test_scene_distribution_ranges() -> None:
    for seed in range(50):
        scene, timing = world.draw_episode(seed, 0)
        for xy in (scene.cube_xy, scene.plate_xy):
            assert world.WORKSPACE_X[0] <= xy[0] <= world.WORKSPACE_X[1]
            assert world.WORKSPACE_Y[0] <= xy[1] <= world.WORKSPACE_Y[1]
        assert np.linalg.norm(scene.cube_xy - scene.plate_xy) >= world.MIN_CUBE_PLATE_DISTANCE
        assert scene.cube_color != scene.plate_color
        assert np.abs(scene.q_start - world.Q_READY).max() <= world.Q_START_NOISE
        assert world.SPEED_RANGE[0] <= timing.speed <= world.SPEED_RANGE[1]


def test_camera_key_and_fps_match_the_sample_mapping() -> None:
    mapping = tomllib.loads((SAMPLE / "mapping.toml").read_text())
    cam = mapping["features"][world.CAMERA_KEY]
    assert (cam["width"], cam["height"]) == (world.IMAGE_SIZE, world.IMAGE_SIZE)
    assert mapping["dataset"]["fps"] == world.FPS
    assert len(mapping["features"]["observation.state"]["joints"]) == len(world.JOINT_NAMES)


def test_gripper_step_speed_and_cube_stop() -> None:
    dt = 0.01
    # Free closing: GRIPPER_SPEED * dt per step, down to the command
    assert world.gripper_step(0.08, 0.0, dt) == pytest.approx(0.08 - world.GRIPPER_SPEED * dt)
    assert world.gripper_step(0.0005, 0.0, dt) == 0.0
    # With the cube between the fingers it stops at the cube width
    width = 0.08
    for _ in range(100):
        width = world.gripper_step(width, 0.0, dt, min_width=world.CUBE_SIZE)
    assert width == pytest.approx(world.CUBE_SIZE)
    # Commands beyond the range are clamped
    assert world.gripper_step(0.079, 1.0, dt) == pytest.approx(world.GRIPPER_MAX_WIDTH)
