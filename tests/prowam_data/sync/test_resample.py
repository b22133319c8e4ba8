"""Resampling onto the fps grid: exact grid times, hold/linear/nearest, staleness drops."""

from __future__ import annotations

import numpy as np
import pytest

from prowam_data.sync import NS_PER_S, Stream, SyncError, make_grid, resample

MS = 1_000_000


def numeric(t_ms: list[float], values: list[float], interpolation: str = "hold", stale_ms: float = 100) -> Stream:
    return Stream(
        key="observation.state",
        topic="/s",
        t_ns=(np.asarray(t_ms) * MS).astype(np.int64),
        values=np.asarray(values, dtype=np.float64)[:, None],
        interpolation=interpolation,
        max_staleness_ns=int(stale_ms * MS),
    )


def image(t_ms: list[float], stale_ms: float = 100) -> Stream:
    return Stream(
        "observation.images.cam", "/cam", (np.asarray(t_ms) * MS).astype(np.int64), None, "nearest", int(stale_ms * MS)
    )


def test_grid_is_integer_and_covers_overlap() -> None:
    a = numeric([0, 1000], [0, 1])
    b = numeric([100, 1100], [0, 1])
    grid = make_grid([a, b], fps=3)
    assert grid.dtype == np.int64
    assert grid[0] == 100 * MS
    assert (np.diff(grid) >= NS_PER_S // 3).all() and (np.diff(grid) <= NS_PER_S // 3 + 1).all()
    assert grid[-1] <= 1000 * MS and grid[-1] + NS_PER_S // 3 > 1000 * MS  # last frame the data covers


def test_hold_linear_nearest_values() -> None:
    t = [0, 100, 200, 300, 400]
    v = [0.0, 1.0, 2.0, 3.0, 4.0]
    cam = image([0, 40, 160, 240, 400])
    grid, (hold, lin, img), report = resample(
        [numeric(t, v, "hold"), numeric(t, v, "linear"), cam], fps=20
    )  # 50 ms grid
    assert list(grid // MS) == list(range(0, 401, 50))
    np.testing.assert_allclose(hold.values[:, 0], [0, 0, 1, 1, 2, 2, 3, 3, 4])
    np.testing.assert_allclose(lin.values[:, 0], np.arange(9) * 0.5)
    assert list(img.index) == [0, 1, 1, 2, 2, 3, 3, 4, 4]  # nearest; ties go to the earlier sample
    assert report.kept_frames == 9 and report.dropped == {}
    assert report.worst_staleness_s["observation.images.cam"] == pytest.approx(0.06)


def test_stale_frames_are_dropped_and_counted() -> None:
    # a 300 ms gap in the state stream: frames inside it are stale at 100 ms
    state = numeric([0, 100, 200, 500, 600, 700], [0, 1, 2, 5, 6, 7], "hold", stale_ms=100)
    cam = image(list(range(0, 701, 50)))
    grid, (s, _), report = resample([state, cam], fps=10)
    kept_ms = list(grid // MS)
    assert kept_ms == [0, 100, 200, 300, 500, 600, 700]
    assert report.grid_frames == 8 and report.kept_frames == 7
    assert sum(report.dropped.values()) == 1
    (reason,) = report.dropped
    assert "observation.state" in reason and "/s" in reason
    np.testing.assert_allclose(s.values[:, 0], [0, 1, 2, 2, 5, 6, 7])


def test_linear_needs_both_neighbours_fresh() -> None:
    state = numeric([0, 300], [0, 3], "linear", stale_ms=100)
    cam = image(list(range(0, 301, 10)))
    grid, _, report = resample([state, cam], fps=10)
    assert list(grid // MS) == [0, 300]
    assert report.kept_frames == 2


@pytest.mark.parametrize(
    ("stream", "match"),
    [
        (numeric([0, 100, 50, 200], [0, 1, 2, 3]), "non-monotonic stamps on /s: message 2 is 50.000 ms earlier"),
        (numeric([0, 100, 200], [0, float("nan"), 2]), "NaN or inf in /s .* at message 1"),
        (numeric([], []), "no messages on /s"),
    ],
)
def test_bad_streams(stream: Stream, match: str) -> None:
    with pytest.raises(SyncError, match=match):
        resample([stream, image([0, 100, 200])], fps=10)


def test_no_overlap() -> None:
    with pytest.raises(SyncError, match="do not overlap"):
        resample([numeric([0, 100], [0, 1]), image([500, 600])], fps=10)


def test_deterministic() -> None:
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 2000, 300)).tolist()
    v = rng.normal(size=300).tolist()
    a = resample([numeric(t, v, "linear"), image(list(range(0, 2000, 66)))], fps=15)
    b = resample([numeric(t, v, "linear"), image(list(range(0, 2000, 66)))], fps=15)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1][0].values, b[1][0].values)
