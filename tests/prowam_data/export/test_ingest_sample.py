"""The committed sample ingests into a LeRobot dataset that matches its source logs.

Expected values are recomputed straight from the logs with the third-party readers
(mcap_ros2 / rosbags), not with prowam's own readers.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from lerobot_helpers import load
from sample_episodes import GT_EPISODES

from prowam_cli.main import main
from prowam_data.constants import PROWAM_META_FILE

REPO = Path(__file__).resolve().parents[3]
SAMPLE = REPO / "sample_data"
MAPPING = SAMPLE / "mapping.toml"
GT = {"episodes": GT_EPISODES}  # the episodes the session's sample_dataset holds (tests/conftest.py)
FPS = 15


@pytest.fixture
def mcap_dataset(sample_dataset: Path) -> Path:
    """The MCAP sample, ingested once per session (tests/conftest.py)."""
    return sample_dataset


def mcap_messages(path: Path) -> dict[str, list[tuple[int, int | None, object]]]:
    """topic -> [(receive t_ns, header t_ns, decoded msg)] with mcap_ros2's own decoder."""
    from mcap_ros2.reader import read_ros2_messages

    out: dict[str, list[tuple[int, int | None, object]]] = {}
    for m in read_ros2_messages(str(path)):
        hdr = getattr(m.ros_msg, "header", None)
        h_ns = hdr.stamp.sec * 10**9 + hdr.stamp.nanosec if hdr is not None else None
        out.setdefault(m.channel.topic, []).append((m.log_time_ns, h_ns, m.ros_msg))
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def test_episodes_frames_tasks(mcap_dataset: Path) -> None:
    ds = load(mcap_dataset)
    episodes = GT["episodes"]
    assert ds.num_episodes == len(episodes) >= 10
    lengths = [int(n) for n in ds.meta.episodes["length"]]
    for ep, n in zip(episodes, lengths, strict=True):
        assert abs(n - ep["duration_s"] * FPS) <= 1, (ep["name"], n, ep["duration_s"])
    tasks = {ep["instruction"] for ep in episodes}
    assert set(ds.meta.tasks.index) == tasks
    for k, ep in enumerate(episodes):
        first = int(ds.meta.episodes["dataset_from_index"][k])
        assert ds[first]["task"] == ep["instruction"]


def test_metadata_records_sources_and_sync(mcap_dataset: Path) -> None:
    meta = json.loads((mcap_dataset / PROWAM_META_FILE).read_text())
    eps = meta["ingest"]["episodes"]
    assert [Path(e["source"]).name for e in eps] == [f"{ep['name']}.mcap" for ep in GT["episodes"]]
    for e in eps:
        assert len(e["files"]) == 1 and len(e["files"][0]["sha256"]) == 64
        assert e["sync"]["dropped_frames"] == 0 and e["sync"]["kept_frames"] == e["frames"]
        assert e["action_source"] == "topic /joint_command"
    assert meta["ingest"]["mapping"]["dataset"]["fps"] == FPS
    assert "[features.action]" in meta["ingest"]["mapping_text"]


@pytest.mark.parametrize("k", [0, 5])
def test_state_action_images_equal_source(mcap_dataset: Path, k: int) -> None:
    ds = load(mcap_dataset)
    meta = json.loads((mcap_dataset / PROWAM_META_FILE).read_text())
    ep = meta["ingest"]["episodes"][k]
    src = mcap_messages(Path(ep["source"]))
    start = int(ds.meta.episodes["dataset_from_index"][k])
    n = int(ds.meta.episodes["length"][k])
    grid = ep["sync"]["t_start_ns"] + (np.arange(n, dtype=np.int64) * 10**9) // FPS

    # state: linear interpolation of JointState.position on header stamps
    js = src["/joint_states"]
    t_js = np.array([h for _, h, _ in js], dtype=np.int64)
    q = np.array([list(m.position) for _, _, m in js])
    want_state = np.stack([np.interp(grid, t_js, q[:, j]) for j in range(q.shape[1])], axis=1)
    # action: hold of the last /joint_command (no header: receive time) at or before t
    cmd = src["/joint_command"]
    t_cmd = np.array([t for t, _, _ in cmd], dtype=np.int64)
    a = np.array([list(m.data)[:8] for _, _, m in cmd])
    want_action = a[np.searchsorted(t_cmd, grid, side="right") - 1]

    rows = ds.hf_dataset.select(range(start, start + n))
    got_state = np.array(rows["observation.state"])
    got_action = np.array(rows["action"])
    np.testing.assert_allclose(got_state, want_state, atol=1e-6)
    np.testing.assert_allclose(got_action, want_action, atol=1e-6)
    assert np.array(rows["timestamp"]) == pytest.approx(np.arange(n) / FPS, abs=1e-6)

    # images: the nearest source JPEG (header stamps), decoded, PSNR >= 30 dB
    cams = src["/camera/color/image_raw/compressed"]
    t_cam = np.array([h for _, h, _ in cams], dtype=np.int64)
    for f in (0, n // 2, n - 1):
        j = int(np.argmin(np.abs(t_cam - grid[f])))
        bgr = cv2.imdecode(np.frombuffer(bytes(cams[j][2].data), np.uint8), cv2.IMREAD_COLOR)
        want = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        got = (ds[start + f]["observation.images.front"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
        assert got.shape == want.shape
        assert psnr(got, want) >= 30.0, (k, f, psnr(got, want))


def test_three_formats_give_same_numeric_data(tmp_path: Path, mcap_dataset: Path) -> None:
    names = [ep["name"] for ep in GT["episodes"][:3]]
    outs = {}
    for fmt, pattern in (("ros1", "{}.bag"), ("ros2_sqlite3", "{}"), ("mcap", "{}.mcap")):
        src = tmp_path / f"src_{fmt}"
        src.mkdir()
        for name in names:
            p = SAMPLE / fmt / pattern.format(name)
            (shutil.copytree if p.is_dir() else shutil.copy)(p, src / p.name)
        outs[fmt] = tmp_path / f"ds_{fmt}"
        assert main(["ingest", str(src), "--mapping", str(MAPPING), "--out", str(outs[fmt])]) == 0
    tables = {fmt: load(out).hf_dataset for fmt, out in outs.items()}
    ref = tables["mcap"]
    for fmt, table in tables.items():
        assert len(table) == len(ref), fmt
        for col in ("observation.state", "action", "observation.gripper", "timestamp", "episode_index", "task_index"):
            np.testing.assert_array_equal(np.array(table[col]), np.array(ref[col]), err_msg=f"{fmt} {col}")
    # and the first three episodes of the full MCAP ingest are the same episodes
    full = load(mcap_dataset).hf_dataset.select(range(len(ref)))
    np.testing.assert_array_equal(np.array(full["observation.state"]), np.array(ref["observation.state"]))


def test_inspect_dataset(mcap_dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", str(mcap_dataset), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["kind"] == "dataset"
    assert summary["episodes"] == len(GT["episodes"])
    assert summary["frames"] == sum(summary["episode_lengths"])
    assert summary["features"]["observation.images.front"]["dtype"] == "video"
    assert summary["prowam_labels"] == []
