"""One worker reads the next episodes' first pass in a helper process: errors from there, and a helper
that dies, behave as the inline first pass does."""

from __future__ import annotations

import importlib
import logging
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from prowam_cli.main import main
from prowam_data.export.ingest import _Prefetcher, first_pass
from prowam_data.export.parts import whole
from prowam_data.mapping import load_mapping

ingest_mod = importlib.import_module("prowam_data.export.ingest")  # the package exports a function of that name
WriteEpisode = Callable[..., Path]


@pytest.fixture(autouse=True)
def always_read_ahead(monkeypatch: pytest.MonkeyPatch) -> None:
    """The test logs are small: read ahead whatever their size."""
    monkeypatch.setattr(ingest_mod, "READ_AHEAD_MIN_BYTES", 0)


CASES = {
    "truncated": (dict(), "truncated|damaged|invalid"),
    "missing topic": (dict(drop_topic="/cmd"), "/cmd"),
    "non-monotonic": (dict(back_at=10), "non-monotonic stamps on /joint_states: message 10"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_an_error_read_ahead_names_its_log(
    write_episode: WriteEpisode,
    mapping_file: Path,
    tmp_path: Path,
    case: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    knobs, match = CASES[case]
    good = write_episode("a_good")
    bad = write_episode("b_bad", **knobs)  # the second log: its first pass runs in the helper
    if case == "truncated":
        bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    out = tmp_path / "ds"
    started: list[int] = []
    real = ingest_mod._Prefetcher.__init__
    monkeypatch.setattr(ingest_mod._Prefetcher, "__init__", lambda self, *a: started.append(1) or real(self, *a))
    rc = main(["ingest", str(good), str(bad), "--mapping", str(mapping_file), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert started == [1]  # the error came from the helper's first pass
    assert rc == 1
    # datasets' "Map" bars of the good episode: the CLI silences them only when it is imported before
    # tqdm, as in a real run, not in a test process where another module imported tqdm first
    lines = [ln for ln in err.strip().splitlines() if "examples/s" not in ln]
    assert len(lines) == 1, err
    assert str(bad) in lines[0] and re.search(match, lines[0], flags=re.I), lines[0]
    assert not out.exists()


def _same_first_pass(a: ingest_mod.FirstPass, b: ingest_mod.FirstPass) -> None:
    assert a[0] == b[0]  # digests
    ea, eb = a[1], b[1]
    assert ea.task == eb.task and ea.num_frames == eb.num_frames
    np.testing.assert_array_equal(ea.grid_t_ns, eb.grid_t_ns)
    assert sorted(ea.numeric) == sorted(eb.numeric)
    for key in ea.numeric:
        np.testing.assert_array_equal(ea.numeric[key], eb.numeric[key])


@pytest.fixture
def three_parts(write_episode: WriteEpisode) -> list:
    return [whole(write_episode(f"ep{i}", "mcap" if i % 2 else "ros1", seconds=1.0 + 0.1 * i)) for i in range(3)]


def test_read_ahead_equals_inline(three_parts: list, mapping_file: Path) -> None:
    mapping = load_mapping(mapping_file)
    ahead = _Prefetcher(list(enumerate(three_parts)), mapping)
    try:
        for k, part in enumerate(three_parts):
            _same_first_pass(ahead.result(k), first_pass(part, mapping))
    finally:
        ahead.close()


def test_a_dead_helper_falls_back_to_reading_here(
    three_parts: list, mapping_file: Path, caplog: pytest.LogCaptureFixture
) -> None:
    mapping = load_mapping(mapping_file)
    ahead = _Prefetcher(list(enumerate(three_parts)), mapping)
    try:
        for proc in list(ahead._pool._processes.values()):  # the helper dies (e.g. the OOM killer)
            proc.kill()
            proc.join()
        with caplog.at_level(logging.WARNING, logger="prowam_data.export.ingest"):
            for k, part in enumerate(three_parts):
                _same_first_pass(ahead.result(k), first_pass(part, mapping))
    finally:
        ahead.close()
    assert "the read-ahead process died" in caplog.text
