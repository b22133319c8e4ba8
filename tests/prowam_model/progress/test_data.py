"""WindowStream: episode-aware windows, and the time-warp augmentation (prowam_model/progress/data.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prowam_model.episodes import EpisodeData
from prowam_model.progress.data import WindowStream, piecewise_visit_frames, visit_frames


def episode(index: int, length: int) -> EpisodeData:
    """Frames whose pixels, actions and targets all encode the frame index, so a window shows which it took."""
    frames = torch.arange(length)
    return EpisodeData(
        episode_index=index,
        task="pick",
        images=(frames % 256).to(torch.uint8)[:, None, None, None].expand(length, 3, 2, 2).contiguous(),
        prev_action=frames.float()[:, None].expand(length, 2).contiguous(),
        prefix_target=torch.nn.functional.one_hot(frames * 4 // length, 4).float(),
        prefix_mask=torch.ones(4, dtype=torch.bool),
        progress_time=frames.float() / (length - 1),
        valid=torch.ones(length, dtype=torch.bool),
    )


EPISODES = [episode(0, 40), episode(1, 53), episode(2, 31)]


def walk(stream: WindowStream, row: int, steps: int) -> list[dict[str, torch.Tensor]]:
    """Row ``row``'s valid frames over ``steps`` windows, split into episode visits."""
    visits: list[dict[str, list[torch.Tensor]]] = []
    for step in range(steps):
        win = stream.at(step)
        i = list(stream.rows).index(row)
        if win.is_first[i, 0]:
            visits.append({"frame": [], "t": [], "r": [], "episode": []})
        v = win.valid[i]
        visits[-1]["frame"].append(win.prev_action[i, v, 0].long())  # prev_action encodes the frame index
        visits[-1]["t"].append(win.t[i, v])
        visits[-1]["r"].append(win.r[i, v])
        visits[-1]["episode"].append(win.episode[i].expand(int(v.sum())))
    return [{k: torch.cat(x) for k, x in visit.items()} for visit in visits]


def test_visit_frames_at_each_speed() -> None:
    np.testing.assert_array_equal(visit_frames(10, 1.0), np.arange(10))
    np.testing.assert_array_equal(visit_frames(10, 2.0), [0, 2, 4, 6, 8])
    np.testing.assert_array_equal(visit_frames(5, 0.5), [0, 0, 1, 2, 2, 2, 3, 4, 4])  # rint: half to even
    for speed in (0.37, 0.5, 1.0, 1.3, 2.0, 2.9):
        frames = visit_frames(40, speed)
        assert frames[0] == 0 and frames[-1] <= 39 and frames[-1] > 39 - speed - 1
        assert np.all(np.diff(frames) >= 0) and len(frames) == int((39) / speed + 1e-9) + 1


def test_without_warp_every_visit_is_the_recorded_episode() -> None:
    stream = WindowStream(EPISODES, 2, 8, seed=1)
    for row in (0, 1):
        visits = walk(stream, row, 40)
        assert len(visits) >= 3
        for visit in visits[:-1]:  # the last visit may be cut off by the step count
            ep = EPISODES[int(visit["episode"][0])]
            torch.testing.assert_close(visit["frame"], torch.arange(ep.length))
            torch.testing.assert_close(visit["t"], torch.arange(ep.length))
            torch.testing.assert_close(visit["r"], ep.progress_time)


def test_time_warp_replays_visits_at_drawn_speeds_with_recorded_targets() -> None:
    stream = WindowStream(EPISODES, 2, 8, seed=1, speed_range=(0.5, 2.0))
    lengths = []
    for row in (0, 1):
        for visit in walk(stream, row, 60)[:-1]:
            ep = EPISODES[int(visit["episode"][0])]
            frames, n = visit["frame"], len(visit["frame"])
            torch.testing.assert_close(visit["t"], torch.arange(n))  # steps of the visit
            torch.testing.assert_close(visit["r"], ep.progress_time[frames])  # progress of the recorded frame
            assert frames[0] == 0 and frames[-1] >= ep.length - 3 and bool(torch.all(frames.diff() >= 0))
            speed = (ep.length - 1) / (n - 1)
            assert 0.5 - 0.05 <= speed <= 2.0 + 0.1
            lengths.append(n / ep.length)
    assert max(lengths) / min(lengths) > 1.5  # visits differ in speed, so step counts do not give progress
    win = stream.at(3)
    frames = win.prev_action[..., 0].long()  # images, targets and r follow the same recorded frames
    assert torch.equal(win.images[:, :, 0, 0, 0][win.valid], (frames.float() / 255.0)[win.valid])
    # deterministic in (seed, row, step), and the same rows whichever process holds them
    again = WindowStream(EPISODES, 2, 8, seed=1, speed_range=(0.5, 2.0), rows=range(1, 2))
    for step in (0, 7, 30):
        torch.testing.assert_close(again.at(step).prev_action[0], stream.at(step).prev_action[1])
    other = WindowStream(EPISODES, 2, 8, seed=2, speed_range=(0.5, 2.0))
    assert any(not torch.equal(other.at(s).t, stream.at(s).t) for s in range(20))


def test_piecewise_visit_frames() -> None:
    # speeds 1, 2, 0.5, 1, 1 for 2 steps each: positions 0 1 2 4 6 6.5 7 8 9 (then 10 > T - 1 = 9)
    np.testing.assert_array_equal(
        piecewise_visit_frames(10, np.array([1.0, 2.0, 0.5, 1.0, 1.0]), 2), [0, 1, 2, 4, 6, 6, 7, 8, 9]
    )
    speeds = np.full(9, 1.25)  # constant speed (exact in binary): the frames of one speed per visit
    np.testing.assert_array_equal(piecewise_visit_frames(40, speeds, 4), visit_frames(40, 1.25))
    with pytest.raises(ValueError, match="do not reach frame 39"):
        piecewise_visit_frames(40, np.ones(3), 4)
    with pytest.raises(ValueError, match="segment_steps = 0"):
        piecewise_visit_frames(40, np.ones(3), 0)


def test_speed_changes_inside_a_visit_every_segment() -> None:
    seg = 4
    stream = WindowStream(EPISODES, 2, 8, seed=3, speed_range=(0.5, 2.0), speed_segment_steps=seg)
    changed = 0
    for row in (0, 1):
        for visit in walk(stream, row, 60)[:-1]:
            ep = EPISODES[int(visit["episode"][0])]
            frames = visit["frame"]
            torch.testing.assert_close(visit["t"], torch.arange(len(frames)))
            torch.testing.assert_close(visit["r"], ep.progress_time[frames])
            assert frames[0] == 0 and frames[-1] >= ep.length - 3 and bool(torch.all(frames.diff() >= 0))
            # mean speed of each piece of seg steps, from the recorded frames it covered
            piece = frames[: len(frames) // seg * seg].view(-1, seg).float()
            rates = (piece[1:, 0] - piece[:-1, 0]) / seg
            assert bool(torch.all((rates >= 0.5 - 0.3) & (rates <= 2.0 + 0.3)))
            changed += int(rates.max() - rates.min() > 0.5)  # the speed moved inside this visit
    assert changed >= 4
    again = WindowStream(EPISODES, 2, 8, seed=3, speed_range=(0.5, 2.0), speed_segment_steps=seg)
    for step in (0, 9, 31):
        torch.testing.assert_close(again.at(step).prev_action, stream.at(step).prev_action)
    with pytest.raises(ValueError, match="speed_segment_steps = -1"):
        WindowStream(EPISODES, 1, 8, seed=0, speed_segment_steps=-1)


@pytest.mark.parametrize("speed_range", [(0.0, 1.0), (2.0, 1.0), (-1.0, 2.0)])
def test_bad_speed_range(speed_range: tuple[float, float]) -> None:
    with pytest.raises(ValueError, match="speed_range"):
        WindowStream(EPISODES, 1, 8, seed=0, speed_range=speed_range)


def test_action_noise_perturbs_only_the_previous_actions() -> None:
    kwargs = {"speed_range": (0.5, 2.0), "speed_segment_steps": 4}
    clean = WindowStream(EPISODES, 3, 8, seed=2, **kwargs)
    noisy = WindowStream(EPISODES, 3, 8, seed=2, action_noise_std=0.5, **kwargs)
    shard = WindowStream(EPISODES, 3, 8, seed=2, action_noise_std=0.5, rows=range(1, 3), **kwargs)
    diffs = []
    for step in range(40):
        a, b = clean.at(step), noisy.at(step)
        for name in ("images", "is_first", "t", "r", "prefix_target", "valid", "episode"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), msg=name)
        diffs.append(b.prev_action - a.prev_action)
        torch.testing.assert_close(shard.at(step).prev_action, b.prev_action[1:])  # per row, not per shard
    d = torch.cat(diffs)
    assert abs(float(d.std()) - 0.5) < 0.03 and abs(float(d.mean())) < 0.03, (float(d.std()), float(d.mean()))
    again = WindowStream(EPISODES, 3, 8, seed=2, action_noise_std=0.5, **kwargs)
    torch.testing.assert_close(again.at(17).prev_action, noisy.at(17).prev_action)
    other_noise = (
        WindowStream(EPISODES, 3, 8, seed=3, action_noise_std=0.5, **kwargs).at(0).prev_action
        - WindowStream(EPISODES, 3, 8, seed=3, **kwargs).at(0).prev_action
    )
    assert float((other_noise - d[:3]).abs().max()) > 0.1  # another seed, other noise
    with pytest.raises(ValueError, match="action_noise_std = -0.1 must be >= 0"):
        WindowStream(EPISODES, 1, 8, seed=0, action_noise_std=-0.1)


def test_action_offset_is_one_constant_per_visit() -> None:
    """action_offset_std shifts a_{t-1} by one offset per visit: constant over the visit's windows, new at
    each visit (is_first), nothing else changed, the same on a shard, and other offsets for another seed."""
    kwargs = {"speed_range": (0.5, 2.0), "speed_segment_steps": 4}
    clean = WindowStream(EPISODES, 3, 8, seed=2, **kwargs)
    shifted = WindowStream(EPISODES, 3, 8, seed=2, action_offset_std=0.5, **kwargs)
    shard = WindowStream(EPISODES, 3, 8, seed=2, action_offset_std=0.5, rows=range(1, 3), **kwargs)
    visits: list[torch.Tensor] = []  # row 0's offset of each visit
    for step in range(60):
        a, b = clean.at(step), shifted.at(step)
        for name in ("images", "is_first", "t", "r", "prefix_target", "valid", "episode"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), msg=name)
        torch.testing.assert_close(shard.at(step).prev_action, b.prev_action[1:])  # per row, not per shard
        d = (b.prev_action - a.prev_action)[0][a.valid[0]]  # (frames, A)
        torch.testing.assert_close(d, d[:1].expand_as(d))  # one offset over the window
        if a.is_first[0, 0]:
            visits.append(d[0])
        else:
            torch.testing.assert_close(d[0], visits[-1])  # and over the visit
    assert len(visits) >= 8 and all(not torch.allclose(x, y) for x, y in zip(visits[:-1], visits[1:], strict=True))
    v = torch.stack(visits)
    assert 0.3 < float(v.std()) < 0.7, float(v.std())
    other = WindowStream(EPISODES, 3, 8, seed=3, action_offset_std=0.5, **kwargs).at(0).prev_action
    assert float((other - WindowStream(EPISODES, 3, 8, seed=3, **kwargs).at(0).prev_action - v[0]).abs().max()) > 0.1
    with pytest.raises(ValueError, match="action_offset_std = -0.1 must be >= 0"):
        WindowStream(EPISODES, 1, 8, seed=0, action_offset_std=-0.1)
