"""The multi-step tasks' scenes and plans (prowam_env.tasks), and the renderer they share with the sample."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

from prowam_env import world
from prowam_env.tasks import (
    PAUSE_S_RANGE,
    TASKS,
    draw_task_episode,
    plan_task,
)

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data"
D_WINDOW_S = 2 * 20 / world.FPS  # the gate's D_pre + D_post = 20 + 20 frames at 15 fps


def test_the_renderer_still_draws_the_committed_frames(gen: ModuleType, gen_episode0: tuple) -> None:
    """render_objects (several plates and cubes) draws one plate and one cube as the committed sample:
    a frame re-rendered and re-encoded is byte for byte the one in the committed MCAP."""
    model, data, ep = gen_episode0
    cam = gen.make_camera()
    topic = "/camera/color/image_raw/compressed"
    for i, msg in enumerate(read_ros2_messages(str(SAMPLE / "mcap" / "episode_000.mcap"), topics=[topic])):
        if i in (0, 30, 60):  # before, during and after the grasp
            assert gen.encode_jpeg(ep.frame(model, data, cam, i * 10**9 // world.FPS)) == bytes(msg.ros_msg.data), i
        if i > 60:
            break


@pytest.mark.parametrize("task", TASKS)
def test_scenes_are_deterministic_distinct_and_apart(task: str) -> None:
    a, ta = draw_task_episode(task, 3, 5)
    b, tb = draw_task_episode(task, 3, 5)
    assert a.to_dict() == b.to_dict() and ta == tb
    assert draw_task_episode(task, 3, 6)[0].to_dict() != a.to_dict()
    for index in range(30):
        scene, timing = draw_task_episode(task, 0, index)
        colours = [*scene.cube_colors, *scene.plate_colors]
        assert len(set(colours)) == len(colours) == 3
        centres = [*scene.plate_xy, *(xy for xy, p in zip(scene.cube_xy, scene.cube_on_plate, strict=True) if p < 0)]
        gaps = [np.linalg.norm(p - q) for i, p in enumerate(centres) for q in centres[i + 1 :]]
        assert min(gaps) >= world.MIN_CUBE_PLATE_DISTANCE
        assert all(PAUSE_S_RANGE[0] <= leg.pause_s <= PAUSE_S_RANGE[1] for leg in timing.legs[1:])
        assert len(scene.legs) == len(timing.legs) == 2


def test_unknown_task_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown task 'spin'"):
        draw_task_episode("spin", 0, 0)


def _poses(task: str, index: int) -> tuple:
    model, data = world.load_panda()
    scene, timing = draw_task_episode(task, 0, index)
    plan = plan_task(model, data, scene, timing)
    return scene, plan, {w.name: w for w in plan.waypoints}


def test_round_trip_ends_where_its_first_grasp_began() -> None:
    """The cube starts at plate A's centre and comes back there with its first yaw; the last retreat
    pose is the first pre-grasp pose, so the last frames look like the start of the first grasp."""
    for index in range(5):
        scene, plan, wp = _poses("roundtrip", index)
        assert scene.cube_on_plate == (0,) and np.allclose(scene.cube_xy[0], scene.plate_xy[0])
        assert [(leg.cube, leg.target, leg.onto_cube) for leg in scene.legs] == [(0, 1, False), (0, 0, False)]
        first, last = wp["pre_grasp_1"].oMtcp, wp["retreat_2"].oMtcp
        assert np.allclose(first.homogeneous, last.homogeneous, atol=1e-12)
        assert np.allclose(wp["rest"].oMtcp.homogeneous, last.homogeneous)
        assert "to the" in scene.instruction and scene.instruction.endswith(
            f"back to the {scene.plate_colors[0]} plate"
        )


def test_stack_puts_the_second_cube_on_the_first() -> None:
    scene, plan, wp = _poses("stack", 2)
    assert [(leg.cube, leg.target, leg.onto_cube) for leg in scene.legs] == [(0, 0, False), (1, 0, True)]
    place_1, place_2 = wp["place_1"].oMtcp.translation, wp["place_2"].oMtcp.translation
    assert np.allclose(place_2[:2], place_1[:2]) and place_2[2] == pytest.approx(place_1[2] + world.CUBE_SIZE)
    c1, c2 = scene.cube_colors
    assert (
        scene.instruction
        == f"put the {c1} cube on the {scene.plate_colors[0]} plate and then the {c2} cube on the {c1} cube"
    )


@pytest.mark.parametrize("task", TASKS)
def test_transit_between_interactions_is_longer_than_the_gate_windows(task: str) -> None:
    """From a release to the next close the gap exceeds the gate's two 20-frame windows, so the
    interaction-anchor labels have a transit phase between the legs."""
    for index in range(20):
        _, plan, _ = _poses(task, index)
        (_, open_1), (close_2, _) = plan.closed
        assert (close_2 - open_1) * world.DT > D_WINDOW_S, index
        assert plan.closed_at(plan.closed[0][0]) and not plan.closed_at(open_1)


@pytest.mark.parametrize("task", TASKS)
def test_timing_varies_by_leg_so_time_does_not_give_the_stage(task: str) -> None:
    """The second leg's start (in seconds) spreads over more than a second across scenes: each leg
    draws its own pause and speeds."""
    starts = []
    for index in range(20):
        _, _, wp = _poses(task, index)
        starts.append(wp["pause_2"].tick * world.DT)
    assert max(starts) - min(starts) > 1.0


def test_dropped_cube_rests_on_the_highest_support() -> None:
    plate = np.array([0.5, 0.0])
    lower = world.pin.SE3(np.eye(3), np.array([0.5, 0.0, world.PLATE_HEIGHT + world.CUBE_SIZE / 2]))
    held = world.pin.SE3(world.pin.rpy.rpyToMatrix(0.0, 0.0, 0.3), np.array([0.51, 0.0, 0.3]))
    on_cube = world.dropped(held, [plate], [lower])
    assert on_cube.translation[2] == pytest.approx(world.PLATE_HEIGHT + 1.5 * world.CUBE_SIZE)
    assert np.arctan2(on_cube.rotation[1, 0], on_cube.rotation[0, 0]) == pytest.approx(0.3)
    beside = world.dropped(world.pin.SE3(np.eye(3), np.array([0.5, 0.04, 0.3])), [plate], [lower])
    assert beside.translation[2] == pytest.approx(world.PLATE_HEIGHT + world.CUBE_SIZE / 2)  # onto the plate
    off = world.dropped(world.pin.SE3(np.eye(3), np.array([0.2, 0.3, 0.3])), [plate], [lower])
    assert off.translation[2] == pytest.approx(world.CUBE_SIZE / 2)  # onto the table
