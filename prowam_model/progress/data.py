"""Stage 1's training windows: episodes walked in windows of W frames for truncated backprop.

Every batch row walks whole episodes from t = 0 in consecutive windows of W frames,
carrying the (detached) recurrent state from one window to the next; an episode
that ends inside a window is padded (``valid`` False) and the next one starts the
next window with ``is_first`` True, so a window never starts mid-episode with a
fresh state and a row's text never changes inside a window.

Time-warp augmentation (``speed_range``): each visit of an episode may replay it at a
speed v drawn log-uniformly from the range, i.e. the frames round(k v) for k = 0, 1, ...
(v > 1 skips frames, v < 1 repeats them), each with its own r_t, prefix target and
a_{t-1}. The targets keep the recorded episode's progress, so a visit at speed v
reaches r = 1 after (T - 1) / v steps and counting steps no longer predicts progress:
the encoder has to read it from the observations and actions (README, "What stage 1
learns on the sample"). Evaluation always replays at the recorded speed.

With ``speed_segment_steps = S > 0`` the speed changes inside a visit: a new v is drawn
every S steps (piecewise-constant speed, frames round(sum of the speeds so far)). One
speed per visit can still be undone by estimating v once from the motion and counting;
a speed that changes leaves only the evidence (such as the gripper closing) to say
where in the task the episode is.

``action_offset_std`` adds one N(0, std^2) offset per visit (and action dimension) to
that visit's normalised a_{t-1}: the motion and the gripper's steps stay, the absolute
poses of the training episodes no longer say where in the task a visit is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from prowam_model.episodes import EpisodeData


def visit_frames(length: int, speed: float) -> np.ndarray:
    """Recorded frame indices of a visit at ``speed``: round(k v) for k = 0 .. floor((T - 1) / v)."""
    steps = int(np.floor((length - 1) / speed + 1e-9)) + 1
    return np.minimum(np.rint(np.arange(steps) * speed).astype(np.int64), length - 1)


def piecewise_visit_frames(length: int, speeds: np.ndarray, segment_steps: int) -> np.ndarray:
    """Recorded frame indices of a visit whose speed is ``speeds[k // segment_steps]`` at step k.

    Positions p_0 = 0, p_{k+1} = p_k + v_k, kept while p_k <= T - 1; frames round(p_k).
    ``speeds`` must cover the visit: at least ceil(steps / segment_steps) of them, where
    steps <= (T - 1) / min(speeds) + 1.
    """
    if segment_steps < 1:
        raise ValueError(f"segment_steps = {segment_steps} must be >= 1")
    per_step = np.repeat(np.asarray(speeds, dtype=np.float64), segment_steps)  # (K,) v_k
    pos = np.concatenate([[0.0], np.cumsum(per_step)])  # (K + 1,) p_k
    keep = pos <= length - 1 + 1e-9
    if keep[-1]:
        raise ValueError(f"{len(speeds)} speeds of {segment_steps} steps do not reach frame {length - 1}")
    return np.minimum(np.rint(pos[keep]).astype(np.int64), length - 1)


@dataclass
class Window:
    """One training window per batch row (padded frames have valid False)."""

    images: torch.Tensor  # float32 (B, W, 3, H, W) in [0, 1]
    prev_action: torch.Tensor  # (B, W, A)
    is_first: torch.Tensor  # bool (B, W)
    t: torch.Tensor  # long (B, W) step of the episode visit (its frame index unless time-warped)
    t_norm: torch.Tensor  # (B, W) t / mean training episode length
    r: torch.Tensor  # (B, W) r_t
    prefix_target: torch.Tensor  # (B, W, M_max)
    prefix_mask: torch.Tensor  # bool (B, M_max)
    valid: torch.Tensor  # bool (B, W)
    episode: torch.Tensor  # long (B,) dataset episode index of each row
    tasks: list[str]  # (B,)


class _PlannedWindow(NamedTuple):
    """One window of a row's schedule: which episode, the visit's recorded frames, where it starts."""

    episode: int  # position in WindowStream.episodes
    frames: np.ndarray  # the visit's recorded frame indices (time-warped or not)
    start: int  # step of the visit this window starts at
    action_offset: np.ndarray | None  # the visit's offset on a_{t-1} (action_offset_std), or None


class WindowStream:
    """B rows, each cycling through its own shuffled order of the episodes, W frames at a time.

    The schedule is a pure function of (seed, row, step), so a resumed run sees the same
    windows. ``rows`` selects a shard of the B global rows (data-parallel training: rank r
    takes ``distributed.shard_rows(B)``); row b's schedule does not depend on which rows
    a process holds, so the shards of all ranks, in order, are the single-process batch.
    """

    def __init__(
        self,
        episodes: list[EpisodeData],
        batch: int,
        window: int,
        seed: int,
        rows: range | None = None,
        speed_range: tuple[float, float] = (1.0, 1.0),
        speed_segment_steps: int = 0,
        action_noise_std: float = 0.0,
        action_offset_std: float = 0.0,
    ) -> None:
        lo, hi = speed_range
        if not 0.0 < lo <= hi:
            raise ValueError(f"speed_range = {speed_range} must satisfy 0 < low <= high")
        if speed_segment_steps < 0:
            raise ValueError(f"speed_segment_steps = {speed_segment_steps} must be >= 0 (0 = one speed per visit)")
        if not action_noise_std >= 0.0:  # NaN fails too
            raise ValueError(f"action_noise_std = {action_noise_std} must be >= 0")
        if not action_offset_std >= 0.0:
            raise ValueError(f"action_offset_std = {action_offset_std} must be >= 0")
        self.episodes = episodes
        self.speed_range = (float(lo), float(hi))
        self.speed_segment_steps = speed_segment_steps
        self.action_noise_std = float(action_noise_std)
        self.action_offset_std = float(action_offset_std)
        self.batch = batch  # B, the global number of rows
        self.window = window
        self.seed = seed
        self.rows = range(batch) if rows is None else rows  # the global rows this stream yields
        if self.rows and not (0 <= self.rows[0] and self.rows[-1] < batch):
            raise ValueError(f"rows {self.rows} must lie in range({batch})")
        self.mean_length = float(np.mean([e.length for e in episodes]))
        self._plans: dict[int, list[_PlannedWindow]] = {b: [] for b in self.rows}  # per global row, extended lazily
        self._cycles = dict.fromkeys(self.rows, 0)

    def _extend(self, row: int) -> None:
        rng = np.random.default_rng([self.seed, row, self._cycles[row]])
        # offsets from their own generator, so that the schedule without them is unchanged
        offset_rng = np.random.default_rng([self.seed, row, self._cycles[row], 2])
        self._cycles[row] += 1
        order = rng.permutation(len(self.episodes)).tolist()
        lo, hi = self.speed_range
        seg = self.speed_segment_steps
        action_dim = self.episodes[0].prev_action.shape[1]
        for e in order:
            length = self.episodes[e].length
            # drawn only when augmenting, so that the schedule without it is unchanged
            if hi > lo and seg:
                pieces = -(-(int((length - 1) / lo) + 2) // seg)  # enough pieces at the lowest speed
                speeds = np.exp(rng.uniform(np.log(lo), np.log(hi), size=pieces))
                frames = piecewise_visit_frames(length, speeds, seg)
            else:
                speed = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else lo
                frames = visit_frames(length, speed)
            offset = None
            if self.action_offset_std > 0.0:
                offset = (offset_rng.standard_normal(action_dim) * self.action_offset_std).astype(np.float32)
            self._plans[row].extend(_PlannedWindow(e, frames, s, offset) for s in range(0, len(frames), self.window))

    def at(self, step: int) -> Window:
        """The windows of training step ``step`` (0-based), one per row of ``rows``."""
        rows = []
        for b in self.rows:
            while len(self._plans[b]) <= step:
                self._extend(b)
            rows.append(self._plans[b][step])
        win = self._collate(rows)
        if self.action_noise_std > 0.0:  # per (seed, row, step): the same on any shard
            for i, b in enumerate(self.rows):
                noise = np.random.default_rng([self.seed, b, step, 1]).standard_normal(win.prev_action.shape[1:])
                win.prev_action[i] += torch.from_numpy(noise.astype(np.float32)) * self.action_noise_std
        return win

    def _collate(self, rows: list[_PlannedWindow]) -> Window:
        w = self.window
        first = self.episodes[0]
        b = len(rows)
        images = torch.zeros(b, w, *first.images.shape[1:], dtype=torch.uint8)
        prev = torch.zeros(b, w, first.prev_action.shape[1])
        is_first = torch.zeros(b, w, dtype=torch.bool)
        t = torch.zeros(b, w, dtype=torch.long)
        r = torch.zeros(b, w)
        target = torch.zeros(b, w, first.prefix_target.shape[1])
        mask = torch.zeros(b, first.prefix_mask.shape[0], dtype=torch.bool)
        valid = torch.zeros(b, w, dtype=torch.bool)
        episode = torch.zeros(b, dtype=torch.long)
        tasks = []
        for i, (e, frames, s, offset) in enumerate(rows):
            ep = self.episodes[e]
            n = min(w, len(frames) - s)
            idx = torch.from_numpy(frames[s : s + n])  # recorded frames of steps s .. s + n - 1
            images[i, :n] = ep.images[idx]
            prev[i, :n] = ep.prev_action[idx]
            if offset is not None:
                prev[i, :n] += torch.from_numpy(offset)
            t[i, :n] = torch.arange(s, s + n)  # steps of the visit (= frames without time warp)
            t[i, n:] = s + n - 1
            r[i, :n] = ep.progress_time[idx]
            target[i, :n] = ep.prefix_target[idx]
            mask[i] = ep.prefix_mask
            valid[i, :n] = ep.valid[idx]
            is_first[i, 0] = s == 0
            episode[i] = ep.episode_index
            tasks.append(ep.task)
        return Window(
            images=images.float() / 255.0,
            prev_action=prev,
            is_first=is_first,
            t=t,
            t_norm=t.float() / self.mean_length,
            r=r,
            prefix_target=target,
            prefix_mask=mask,
            valid=valid,
            episode=episode,
            tasks=tasks,
        )
