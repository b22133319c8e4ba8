"""SIGKILL at random points of ingest and of labeling, then rerun / --resume: the dataset
always equals the uninterrupted one, and no kill leaves a dataset with missing episodes.

The number of kill points per command is ``PROWAM_KILL_POINTS`` (default 4, so 8 in all, to keep the
README's test command within its budget; ``PROWAM_KILL_POINTS=50`` is the long run).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot_helpers import load
from synthetic_logs import MAPPING, TYPES, episode_messages

from prowam_data.export.ingest import work_dir_for
from prowam_data.readers.logwriter import write_log

REPO = Path(__file__).resolve().parents[2]
POINTS = int(os.environ.get("PROWAM_KILL_POINTS", "4"))
COLUMNS = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")


def cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from prowam_cli.main import console; console()", *args]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=300)


def kill_at(args: list[str], delay_s: float) -> int:
    """Start ``prowam args``, SIGKILL it after ``delay_s`` (unless it ended); its return code."""
    proc = subprocess.Popen(cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return proc.returncode


def frames_of(root: Path) -> dict[str, np.ndarray]:
    ds = load(root)
    table = ds.hf_dataset.with_format(None)
    out = {c: np.array(table[c]) for c in table.column_names if c in COLUMNS or c.startswith("prowam.")}
    out["_episodes"] = np.array([ds.num_episodes])
    for i in range(0, ds.num_frames, 9):  # decoded frames, not mp4 bytes
        out[f"_frame{i}"] = ds[i]["observation.images.cam"].numpy()
    return out


def assert_same(a: Path, b: Path) -> None:
    fa, fb = frames_of(a), frames_of(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        if k.startswith("_frame"):
            assert np.abs(fa[k] - fb[k]).max() <= 2 / 255, k
        else:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("crash")
    for i in range(4):
        msgs = episode_messages(seconds=1.0 + 0.3 * i, task=f"task {i % 2}")
        write_log(root / "logs" / f"ep{i}.bag", "ros1", TYPES, msgs)
    mapping = root / "mapping.toml"
    mapping.write_text(MAPPING)
    return root / "logs", mapping


def test_sigkill_ingest_then_resume(logs: tuple[Path, Path], tmp_path: Path) -> None:
    src, mapping = logs
    reference = tmp_path / "reference"
    t0 = time.monotonic()
    assert run("ingest", str(src), "--mapping", str(mapping), "--out", str(reference), "--no-progress").returncode == 0
    full_s = time.monotonic() - t0
    delays = np.random.default_rng(7).uniform(0.3, full_s, POINTS)
    for k, delay in enumerate(delays):
        out = tmp_path / f"killed{k}"
        args = ["ingest", str(src), "--mapping", str(mapping), "--out", str(out), "--no-progress"]
        rc = kill_at(args, float(delay))
        if out.exists():  # the kill came after the final rename: the dataset must be complete
            assert_same(out, reference)
            continue
        assert rc == -signal.SIGKILL, (k, delay, rc)
        res = run(*args, "--resume")
        assert res.returncode == 0, (k, delay, res.stderr)
        assert not work_dir_for(out).exists()
        assert_same(out, reference)
        shutil.rmtree(out)


def test_sigkill_labeling_then_rerun(logs: tuple[Path, Path], tmp_path: Path) -> None:
    src, mapping = logs
    base = tmp_path / "base"
    assert run("ingest", str(src), "--mapping", str(mapping), "--out", str(base), "--no-progress").returncode == 0
    unlabeled = digest(base)
    reference = tmp_path / "reference"
    shutil.copytree(base, reference)
    label = ["--robot", "panda", "--joint-names", "j1,j2,j3", "--gripper-key", "", "--no-plots"]
    t0 = time.monotonic()
    assert run("label-gates", str(reference), *label).returncode == 0
    assert run("label-prefix", str(reference), "--tokenizer", "words").returncode == 0
    full_s = time.monotonic() - t0
    delays = np.random.default_rng(11).uniform(0.3, full_s, POINTS)
    for k, delay in enumerate(delays):
        ds = tmp_path / f"ds{k}"
        shutil.copytree(base, ds)
        # kill somewhere in label-gates, or in label-prefix after a finished label-gates
        gates_s = full_s / 2
        in_gates = delay < gates_s
        if in_gates:
            kill_at(["label-gates", str(ds), *label], float(delay))
        else:
            assert run("label-gates", str(ds), *label).returncode == 0
            kill_at(["label-prefix", str(ds), "--tokenizer", "words"], float(delay - gates_s))
        # whatever the kill hit, the dataset opens with all its episodes ...
        assert frames_of(ds)["_episodes"][0] == 4
        # ... and rerunning the killed command (and what follows it) gives exactly the uninterrupted labels
        if in_gates:
            assert run("label-gates", str(ds), *label).returncode == 0
        assert run("label-prefix", str(ds), "--tokenizer", "words").returncode == 0
        assert digest(ds) == digest(reference), (k, delay)
        assert not list(tmp_path.glob(f".ds{k}.prowam-labels*"))  # a rerun cleans a killed run's leftovers
        shutil.rmtree(ds)
    assert digest(base) == unlabeled
