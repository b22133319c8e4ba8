"""SIGKILL mid-run, then ``--resume``: the same episodes and frame data as an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from lerobot_helpers import load

from prowam_cli.main import main
from prowam_data.export.ingest import work_dir_for

WriteEpisode = Callable[..., Path]  # the write_episode fixture of conftest.py
COLUMNS = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")


def assert_same_dataset(a: Path, b: Path) -> None:
    da, db = load(a), load(b)
    assert da.num_episodes == db.num_episodes and da.num_frames == db.num_frames
    assert list(da.meta.tasks.index) == list(db.meta.tasks.index)
    for col in COLUMNS:
        np.testing.assert_array_equal(np.array(da.hf_dataset[col]), np.array(db.hf_dataset[col]), err_msg=col)
    for i in range(0, da.num_frames, 7):  # decoded frames, not mp4 bytes
        fa = da[i]["observation.images.cam"].numpy()
        fb = db[i]["observation.images.cam"].numpy()
        assert np.abs(fa - fb).max() <= 2 / 255, i


def cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from prowam_cli.main import console; console()", *args]


@pytest.fixture
def logs(write_episode: WriteEpisode) -> Path:
    paths = [
        write_episode(f"ep{i}", "ros1" if i % 2 else "mcap", task=f"task {i % 3}", seconds=1.0 + 0.2 * i)
        for i in range(6)
    ]
    return paths[0].parent


@pytest.fixture
def reference(logs: Path, mapping_file: Path, tmp_path: Path) -> Path:
    out = tmp_path / "reference"
    assert main(["ingest", str(logs), "--mapping", str(mapping_file), "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.mark.parametrize("kill_after_shards", [1, 4])
def test_sigkill_then_resume(
    logs: Path, mapping_file: Path, tmp_path: Path, reference: Path, kill_after_shards: int
) -> None:
    out = tmp_path / "killed"
    args = ["ingest", str(logs), "--mapping", str(mapping_file), "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    shards = work_dir_for(out) / "shards"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            done = (
                [p for p in shards.iterdir() if p.is_dir() and not p.name.endswith(".tmp")] if shards.exists() else []
            )
            if len(done) >= kill_after_shards:
                break
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert not out.exists(), "a killed run must not leave a dataset at --out"
    # a plain rerun without --resume would start over; --resume keeps the finished shards
    res = subprocess.run(cli(*args, "--resume"), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"({kill_after_shards}" in res.stdout or "resumed" in res.stdout
    assert not work_dir_for(out).exists()
    assert_same_dataset(out, reference)


def test_resume_refuses_other_inputs(
    logs: Path, mapping_file: Path, tmp_path: Path, write_episode: WriteEpisode, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    work = work_dir_for(out)
    (work / "shards").mkdir(parents=True)
    (work / "plan.json").write_text('{"sources": ["/elsewhere.bag"], "mapping_sha256": "x"}')
    rc = main(["ingest", str(logs), "--mapping", str(mapping_file), "--out", str(out), "--resume"])
    assert rc == 1 and "used other inputs" in capsys.readouterr().err
