"""Interaction-anchor weak labels for HPIM's inter-progress global gate (paper appendix).

Per frame t of an episode:

    e^g_t  gripper open <-> close transitions (hysteresis on the gripper signal)
    e^h_t  end-effector height inside a task-dependent band (off unless configured)
    e^m_t  end-effector speed minimum between motions (only where e^g is unavailable)
    e_t    = e^g_t OR e^h_t OR e^m_t, merged over arms
    c_tau  = 1 for tau in [t - Delta_pre, t + Delta_post] around every e_t = 1,
             then small gaps merged and short isolated regions removed
    y^g_t  = 1 - c_t   (1: search / approach / transit, futures useful; 0: contact-rich)

plus a validity mask (missing proprioception; events contradicting the task).
Everything here is pure array code on one episode; I/O lives in ``label_gates``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prowam_data.labels.config import GateConfig


@dataclass
class GripperEvents:
    closes: list[int]  # frames where the gripper becomes closed (grasps)
    opens: list[int]  # frames where it becomes open (releases)
    reliable: bool  # False: missing or flat signal, no transitions can be read from it
    closed: np.ndarray  # bool (T,) binarized state

    @property
    def frames(self) -> list[int]:
        return sorted(self.closes + self.opens)


@dataclass
class EpisodeLabels:
    anchor_gripper: np.ndarray  # bool (T,) e^g, merged over arms
    anchor_height: np.ndarray  # bool (T,) e^h
    anchor_motion: np.ndarray  # bool (T,) e^m
    interaction: np.ndarray  # bool (T,) c_t
    gate_target: np.ndarray  # float32 (T,) y^g = 1 - c
    valid: np.ndarray  # bool (T,)
    grasps: int  # closing transitions over all arms
    releases: int
    motion_used: bool
    invalid_reason: str = ""  # why the whole episode is invalid ("" if it is not)
    frame_reasons: dict[str, int] = field(default_factory=dict)  # reason -> invalid frames

    @property
    def events(self) -> int:
        return int(self.anchor_gripper.sum() + self.anchor_motion.sum())


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True."""
    padded = np.concatenate([[False], mask.astype(bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def gripper_events(signal: np.ndarray | None, cfg: GateConfig) -> GripperEvents:
    """e^g: transitions of the gripper state, binarized with hysteresis and de-flickered."""
    n = 0 if signal is None else len(signal)
    empty = GripperEvents([], [], False, np.zeros(n, dtype=bool))
    if signal is None or n == 0:
        return empty
    s = np.asarray(signal, dtype=np.float64)
    finite = np.isfinite(s)
    if finite.sum() < 2:
        return empty
    lo_v, hi_v = float(np.nanmin(s)), float(np.nanmax(s))
    if cfg.gripper_thresholds is not None:
        lo, hi = cfg.gripper_thresholds
    else:
        if hi_v - lo_v < cfg.gripper_min_range:
            return empty
        lo, hi = lo_v + cfg.gripper_low * (hi_v - lo_v), lo_v + cfg.gripper_high * (hi_v - lo_v)
    # hysteresis: the state changes only when the signal crosses the far threshold
    high = np.zeros(n, dtype=bool)
    first = int(np.flatnonzero(finite)[0])
    state = bool(s[first] >= (lo + hi) / 2)
    for t in range(n):
        v = s[t]
        if np.isfinite(v):
            if state and v < lo:
                state = False
            elif not state and v > hi:
                state = True
        high[t] = state
    closed = high if cfg.gripper_closed == "high" else ~high
    # flicker: a state held for fewer than gripper_min_hold_frames reverts to the one before
    runs = true_runs(closed) + true_runs(~closed)
    runs.sort()
    for start, stop in runs:
        if start > 0 and stop - start < cfg.gripper_min_hold_frames and stop < n:
            closed[start:stop] = closed[start - 1]
    change = np.flatnonzero(np.diff(closed.astype(np.int8))) + 1
    closes = [int(t) for t in change if closed[t]]
    opens = [int(t) for t in change if not closed[t]]
    return GripperEvents(closes, opens, True, closed)


def height_anchor(z: np.ndarray, band: tuple[float, float] | None) -> np.ndarray:
    """e^h: the end-effector height inside the task's band (all False without a band)."""
    if band is None:
        return np.zeros(len(z), dtype=bool)
    with np.errstate(invalid="ignore"):
        return (z >= band[0]) & (z <= band[1])


def motion_anchor(speed: np.ndarray, cfg: GateConfig) -> np.ndarray:
    """e^m: the slowest frame of each pause between two motions of the end effector."""
    out = np.zeros(len(speed), dtype=bool)
    v = np.where(np.isfinite(speed), speed, np.inf)
    k = 5  # light smoothing against finite-difference noise
    smooth = np.convolve(np.where(np.isinf(v), 0.0, v), np.ones(k) / k, mode="same")
    smooth[np.isinf(v)] = np.inf
    w = cfg.motion_window_frames
    for start, stop in true_runs(smooth < cfg.motion_stop_speed_mps):
        before = smooth[max(0, start - w) : start]
        after = smooth[stop : stop + w]
        moved_before = before.size and np.max(before[np.isfinite(before)], initial=0.0) > cfg.motion_move_speed_mps
        moved_after = after.size and np.max(after[np.isfinite(after)], initial=0.0) > cfg.motion_move_speed_mps
        if moved_before and moved_after:
            out[start + int(np.argmin(smooth[start:stop]))] = True
    return out


def expand(anchors: np.ndarray, d_pre: int, d_post: int) -> np.ndarray:
    """c_tau = 1 iff some anchor t has tau in [t - d_pre, t + d_post]."""
    n = len(anchors)
    c = np.zeros(n, dtype=bool)
    for t in np.flatnonzero(anchors):
        c[max(0, t - d_pre) : min(n, t + d_post + 1)] = True
    return c


def refine(c: np.ndarray, max_gap: int, min_segment: int) -> np.ndarray:
    """Merge gaps of at most ``max_gap`` frames between regions, then drop regions shorter
    than ``min_segment`` frames."""
    out = c.copy()
    runs = true_runs(out)
    for (_, stop), (start, _) in zip(runs, runs[1:], strict=False):
        if start - stop <= max_gap:
            out[stop:start] = True
    for start, stop in true_runs(out):
        if stop - start < min_segment:
            out[start:stop] = False
    return out


def label_episode(
    gripper: np.ndarray | None,
    ee_z: np.ndarray | None,
    ee_speed: np.ndarray | None,
    state_valid: np.ndarray,
    cfg: GateConfig,
) -> EpisodeLabels:
    """All labels of one episode.

    gripper: (T, A) gripper signal per arm, or None; ee_z, ee_speed: (T, A) from FK, or None;
    state_valid: (T,) frames whose proprioception is present and finite.
    """
    n = len(state_valid)
    arms = 0 if gripper is None else gripper.shape[1]
    if ee_z is not None:
        arms = max(arms, ee_z.shape[1])
    e_g = np.zeros(n, dtype=bool)
    e_h = np.zeros(n, dtype=bool)
    e_m = np.zeros(n, dtype=bool)
    grasps = releases = 0
    motion_used = False
    invalid_reason = ""
    for a in range(max(arms, 1)):
        sig = gripper[:, a] if gripper is not None and a < gripper.shape[1] else None
        ev = gripper_events(sig, cfg)
        e_g[ev.frames] = True
        grasps += len(ev.closes)
        releases += len(ev.opens)
        if ee_z is not None and a < ee_z.shape[1]:
            e_h |= height_anchor(ee_z[:, a], cfg.height_band_m)
        use_motion = cfg.motion == "on" or (cfg.motion == "auto" and not ev.reliable)
        if use_motion and ee_speed is not None and a < ee_speed.shape[1]:
            e_m |= motion_anchor(ee_speed[:, a], cfg)
            motion_used = True
        elif not ev.reliable and cfg.motion == "off":
            invalid_reason = invalid_reason or f"arm {a}: no reliable gripper signal and the motion cue is off"
    anchors = e_g | e_h | e_m  # e_t = e^g OR e^h OR e^m, over every arm
    c = refine(expand(anchors, cfg.d_pre, cfg.d_post), cfg.max_gap_frames, cfg.min_segment_frames)
    valid = state_valid.astype(bool).copy()
    frame_reasons: dict[str, int] = {}
    if (~valid).any():
        frame_reasons["missing or non-finite proprioception"] = int((~valid).sum())
    if cfg.expected_grasps is not None and grasps != cfg.expected_grasps and not invalid_reason:
        invalid_reason = f"{grasps} grasp{'s' if grasps != 1 else ''} detected, the task expects {cfg.expected_grasps}"
    if invalid_reason:
        valid[:] = False
    return EpisodeLabels(
        anchor_gripper=e_g,
        anchor_height=e_h,
        anchor_motion=e_m,
        interaction=c,
        gate_target=(1.0 - c).astype(np.float32),  # y^g = 1 - c
        valid=valid,
        grasps=grasps,
        releases=releases,
        motion_used=motion_used,
        invalid_reason=invalid_reason,
        frame_reasons=frame_reasons,
    )


def perturb(gate_target: np.ndarray, valid: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Flip exactly round(fraction * N) of the N valid labels, chosen by ``seed``.

    Returns the perturbed labels and the flipped frame indices (sorted).
    """
    idx = np.flatnonzero(valid)
    k = int(round(fraction * len(idx)))
    rng = np.random.default_rng(seed)
    flipped = np.sort(rng.choice(idx, size=k, replace=False)) if k else np.zeros(0, dtype=np.int64)
    out = gate_target.copy()
    out[flipped] = 1.0 - out[flipped]
    return out, flipped
