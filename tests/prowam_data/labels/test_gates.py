"""Each rule of the interaction-anchor pipeline on hand-built signals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from prowam_data.labels.config import GateConfig
from prowam_data.labels.gates import (
    expand,
    gripper_events,
    height_anchor,
    label_episode,
    motion_anchor,
    perturb,
    refine,
)

T = 300


def width_signal(close_at: list[int], open_at: list[int], n: int = T) -> np.ndarray:
    """A gripper width: 0.08 open, 0.0 closed, switching at the given frames."""
    w = np.full(n, 0.08)
    for c in close_at:
        nxt = min([o for o in open_at if o > c], default=n)
        w[c:nxt] = 0.0
    return w[:, None]  # (T, 1): one arm


def still(n: int = T) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.full((n, 1), 0.3), np.zeros((n, 1)), np.ones(n, dtype=bool)


def test_single_grasp_gives_c_exactly_on_window() -> None:
    z, v, ok = still()
    g = width_signal([100], [])
    lab = label_episode(g, z, v, ok, GateConfig())
    assert np.flatnonzero(lab.anchor_gripper).tolist() == [100]
    assert np.flatnonzero(lab.interaction).tolist() == list(range(80, 121))  # [t - 20, t + 20]
    np.testing.assert_array_equal(lab.gate_target, 1.0 - lab.interaction)  # y = 1 - c
    assert lab.grasps == 1 and lab.releases == 0 and lab.valid.all()


def test_expand_clips_at_episode_edges() -> None:
    e = np.zeros(50, dtype=bool)
    e[[3, 47]] = True
    c = expand(e, 5, 2)
    assert np.flatnonzero(c).tolist() == [0, 1, 2, 3, 4, 5, 42, 43, 44, 45, 46, 47, 48, 49]


def test_small_gaps_are_merged() -> None:
    c = np.zeros(100, dtype=bool)
    c[10:30] = True
    c[35:60] = True  # gap of 5
    c[80:95] = True  # gap of 20
    out = refine(c, max_gap=10, min_segment=0)
    assert out[10:60].all() and not out[60:80].any() and out[80:95].all()


def test_short_isolated_segments_are_removed() -> None:
    c = np.zeros(100, dtype=bool)
    c[10:40] = True
    c[70:74] = True  # 4 frames, 30 frames from the next region
    out = refine(c, max_gap=10, min_segment=10)
    assert out[10:40].all() and not out[70:74].any()
    # ... but a short segment close to a region is merged into it, not removed
    c[45:48] = True
    assert refine(c, max_gap=10, min_segment=10)[40:48].all()


def test_hysteresis_ignores_noise_inside_the_band() -> None:
    rng = np.random.default_rng(0)
    w = np.full(T, 0.08) + rng.normal(0, 0.004, T)
    w[120:200] = 0.0 + rng.normal(0, 0.004, 80)
    w[60] = 0.045  # a dip into the hysteresis band: no transition
    ev = gripper_events(w, GateConfig())
    assert ev.closes == [120] and ev.opens == [200] and ev.reliable


def test_flicker_shorter_than_hold_is_not_a_transition() -> None:
    w = width_signal([100, 150], [102])[:, 0]  # closed for 2 frames at 100, then for real at 150
    ev = gripper_events(w, GateConfig(gripper_min_hold_frames=3))
    assert ev.closes == [150] and ev.opens == []


def test_polarity_high_means_closed() -> None:
    cmd = 1.0 - width_signal([100], [200])[:, 0] / 0.08  # 1 = close command
    ev = gripper_events(cmd, GateConfig(gripper_closed="high"))
    assert ev.closes == [100] and ev.opens == [200]


def test_missing_gripper_switches_to_motion_cue() -> None:
    # the EE moves, pauses around frame 150 (a grasp), moves again
    t = np.arange(T)
    speed = np.where(np.abs(t - 150) < 10, 0.0, 0.2)[:, None]
    z = np.full((T, 1), 0.3)
    ok = np.ones(T, dtype=bool)
    lab = label_episode(None, z, speed, ok, GateConfig())
    assert lab.motion_used
    (anchor,) = np.flatnonzero(lab.anchor_motion)
    assert 140 <= anchor <= 160
    assert lab.interaction[anchor - 20 : anchor + 21].all()
    # a flat (unreliable) gripper signal switches too; a reliable one does not
    assert label_episode(np.zeros((T, 1)), z, speed, ok, GateConfig()).motion_used
    lab_g = label_episode(width_signal([100], []), z, speed, ok, GateConfig())
    assert not lab_g.motion_used and not lab_g.anchor_motion.any()
    # with the motion cue off and no gripper, the episode is invalid
    off = label_episode(None, z, speed, ok, GateConfig(motion="off"))
    assert not off.valid.any() and "no reliable gripper signal" in off.invalid_reason


def test_motion_cue_needs_motion_on_both_sides() -> None:
    speed = np.r_[np.zeros(100), np.full(200, 0.2)]  # still at the start: not an anchor
    assert not motion_anchor(speed, GateConfig()).any()


def test_height_band_only_when_configured() -> None:
    z = np.r_[np.full(100, 0.3), np.full(20, 0.02), np.full(180, 0.3)]
    assert not height_anchor(z, None).any()
    assert np.flatnonzero(height_anchor(z, (0.0, 0.05))).tolist() == list(range(100, 120))
    g = width_signal([], [])
    lab = label_episode(g, z[:, None], np.zeros((T, 1)), np.ones(T, dtype=bool), GateConfig(height_band_m=(0.0, 0.05)))
    assert np.flatnonzero(lab.interaction).tolist() == list(range(80, 140))


def test_bimanual_merges_both_arms() -> None:
    g = np.concatenate([width_signal([60], []), width_signal([], [])], axis=1)
    g[:, 1] = 0.0
    g[200:, 1] = 0.08  # arm 1 opens at 200
    z = np.full((T, 2), 0.3)
    v = np.zeros((T, 2))
    lab = label_episode(g, z, v, np.ones(T, dtype=bool), GateConfig())
    assert np.flatnonzero(lab.anchor_gripper).tolist() == [60, 200]
    assert lab.interaction[40:81].all() and lab.interaction[180:221].all()
    assert lab.grasps == 1 and lab.releases == 1


def test_missing_state_marks_frames_invalid() -> None:
    z, v, ok = still()
    ok[50:70] = False
    lab = label_episode(width_signal([100], []), z, v, ok, GateConfig())
    assert np.flatnonzero(~lab.valid).tolist() == list(range(50, 70))
    assert lab.frame_reasons == {"missing or non-finite proprioception": 20}
    assert not lab.invalid_reason


def test_contradicted_grasp_count_invalidates_episode() -> None:
    z, v, ok = still()
    g = width_signal([100, 200], [150, 250])
    lab = label_episode(g, z, v, ok, GateConfig(expected_grasps=1))
    assert not lab.valid.any()
    assert lab.invalid_reason == "2 grasps detected, the task expects 1"
    assert label_episode(g, z, v, ok, GateConfig(expected_grasps=2)).valid.all()


@pytest.mark.parametrize("fraction", [0.05, 0.1, 0.2])
def test_perturbation_flips_exact_count_deterministically(fraction: float) -> None:
    rng = np.random.default_rng(1)
    y = (rng.random(1000) > 0.5).astype(np.float32)
    valid = rng.random(1000) > 0.1
    out, flipped = perturb(y, valid, fraction, seed=7)
    n_valid = int(valid.sum())
    assert len(flipped) == round(fraction * n_valid)
    assert int((out != y).sum()) == len(flipped)
    assert valid[flipped].all()  # only valid labels
    again, flipped2 = perturb(y, valid, fraction, seed=7)
    np.testing.assert_array_equal(again, out)
    np.testing.assert_array_equal(flipped, flipped2)
    assert not np.array_equal(perturb(y, valid, fraction, seed=8)[1], flipped)


def test_config_rejects_conflicts() -> None:
    with pytest.raises(ValueError, match="gripper_low = 0.8 and gripper_high = 0.7"):
        GateConfig(gripper_low=0.8)
    with pytest.raises(ValueError, match="motion = 'maybe'"):
        dataclasses.replace(GateConfig(), motion="maybe")
    with pytest.raises(ValueError, match="height_band_m = \\[0.1, 0.0\\]"):
        GateConfig(height_band_m=(0.1, 0.0))
