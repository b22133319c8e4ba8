"""label-gates and label-prefix on the ingested sample, checked against the generator's ground truth."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from lerobot_helpers import column, load
from sample_episodes import GT_EPISODES

from prowam_cli.main import main
from prowam_data.constants import GATE_FEATURES, PREFIX_FEATURES, PROWAM_META_FILE

REPO = Path(__file__).resolve().parents[3]
SAMPLE = REPO / "sample_data"
LABELS = SAMPLE / "labels.toml"
GT = {"episodes": GT_EPISODES}  # the episodes the session's sample_dataset holds (tests/conftest.py)
FPS = 15
D_PRE = 20


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def labeled(dataset_copy: Path, tmp_path: Path) -> Path:
    assert main(["label-gates", str(dataset_copy), "--config", str(LABELS), "--plots", str(tmp_path / "plots")]) == 0
    assert main(["label-prefix", str(dataset_copy)]) == 0
    return dataset_copy


def test_events_match_ground_truth(labeled: Path) -> None:
    ds = load(labeled)
    meta = json.loads((labeled / PROWAM_META_FILE).read_text())
    table = ds.hf_dataset.with_format(None)
    ep_col = np.array(table["episode_index"])
    anchor = column(table, "prowam.anchor_gripper")[:, 0]
    y = column(table, "prowam.gate_target")[:, 0]
    valid = column(table, "prowam.gate_valid")[:, 0]
    assert valid.all()
    for k, gt in enumerate(GT["episodes"]):
        t0 = meta["ingest"]["episodes"][k]["sync"]["t_start_ns"]
        want = [(ev["t_ns"] - t0) * FPS / 1e9 for ev in gt["gripper_events"]]  # close, open (frames)
        rows = ep_col == k
        got = np.flatnonzero(anchor[rows])
        assert len(got) == len(want), (k, got, want)  # no spurious events
        for g, w in zip(got, want, strict=True):
            assert abs(g - w) <= 2, (k, g, w)
        frames = np.arange(rows.sum())
        dist = np.min(np.abs(frames[:, None] - got[None, :]), axis=1)
        assert (y[rows][dist <= D_PRE - 2] == 0).all()
        assert (y[rows][dist > 25] == 1).all()
        assert (dist > 25).any()  # the check above is not vacuous


def test_features_readable_for_every_frame(labeled: Path, sample_dataset: Path) -> None:
    ds = load(labeled)
    for key in GATE_FEATURES + PREFIX_FEATURES:
        assert key in ds.meta.features
    shapes = {k: tuple(ds.meta.features[k]["shape"]) for k in GATE_FEATURES + PREFIX_FEATURES}
    assert shapes["prowam.ee_pos"] == (3,) and shapes["prowam.prefix_target"] == (12,)
    table = ds.hf_dataset.with_format(None)
    assert len(table) == ds.num_frames
    for key in GATE_FEATURES + PREFIX_FEATURES:
        col = column(table, key)
        assert col.shape[0] == ds.num_frames and np.isfinite(col).all(), key
    item = ds[ds.num_frames - 1]
    assert item["prowam.progress_time"].item() == pytest.approx(1.0)
    # EE height: the TCP goes down to the cube (about 2.5 cm) and never below the table
    z = column(table, "prowam.ee_pos")[:, 2]
    assert z.min() > 0.0 and z.min() < 0.05
    # the rest of the dataset is untouched: same numeric columns, same video bytes
    before = load(sample_dataset).hf_dataset.with_format(None)
    for col in ("observation.state", "action", "observation.gripper", "timestamp", "index"):
        np.testing.assert_array_equal(np.array(table[col]), np.array(before[col]))
    videos = sorted((sample_dataset / "videos").rglob("*.mp4"))
    assert videos
    for v in videos:
        assert (labeled / v.relative_to(sample_dataset)).read_bytes() == v.read_bytes()
    # tokens per task recorded once in metadata
    prefix = json.loads((labeled / PROWAM_META_FILE).read_text())["label_prefix"]
    assert prefix["tokenizer"]["name"] == "minilm" and prefix["width"] == 12
    assert set(prefix["tasks"]) == {ep["instruction"] for ep in GT["episodes"]}


def test_labels_twice_give_identical_files(labeled: Path, tmp_path: Path) -> None:
    first = tree_digest(labeled)
    assert main(["label-gates", str(labeled), "--config", str(LABELS), "--plots", str(tmp_path / "plots")]) == 0
    assert main(["label-prefix", str(labeled)]) == 0
    assert tree_digest(labeled) == first


def test_timelines_written(labeled: Path, tmp_path: Path) -> None:
    pngs = sorted((tmp_path / "plots").glob("episode_*.png"))
    assert len(pngs) == len(GT["episodes"])
    assert pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--robot", "nope"], "unknown robot 'nope'"),
        (["--state-key", "observation.nothing"], "no 'observation.nothing' feature"),
        (["--joint-names", "a,b,c"], "observation.state has no columns a, b, c"),
    ],
)
def test_bad_robot_or_state_fails_and_leaves_dataset(
    dataset_copy: Path, args: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    before = tree_digest(dataset_copy)
    assert main(["label-gates", str(dataset_copy), "--no-plots", *args]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err and str(dataset_copy) in err
    assert tree_digest(dataset_copy) == before
    assert not list(dataset_copy.parent.glob(f".{dataset_copy.name}.prowam-labels*"))


def test_not_a_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["label-gates", str(tmp_path), "--no-plots"]) == 1
    assert "not a LeRobot dataset" in capsys.readouterr().err
    assert main(["label-prefix", str(tmp_path)]) == 1
    assert "not a LeRobot dataset" in capsys.readouterr().err


def test_foreign_lerobot_dataset_with_flags(
    sample_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A LeRobot dataset prowam did not write: no prowam metadata, other joint names, no gripper."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = load(sample_dataset).hf_dataset.with_format(None)
    ep0 = np.array(src["episode_index"]) == 0
    state = np.array(src["observation.state"], dtype=np.float32)[ep0]
    names = [f"q{i}" for i in range(state.shape[1])]
    root = tmp_path / "foreign"
    ds = LeRobotDataset.create(
        "someone/foreign",
        fps=FPS,
        root=root,
        use_videos=False,
        features={"observation.state": {"dtype": "float32", "shape": (9,), "names": names}},
    )
    for row in state:
        ds.add_frame({"observation.state": row, "task": "pick it"})
    ds.save_episode()
    ds.finalize()
    args = [
        "label-gates",
        str(root),
        "--no-plots",
        "--robot",
        "panda",
        "--gripper-key",
        "",
        "--joint-names",
        ",".join(names[:7]),
    ]
    assert main(args) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "yes" in out.splitlines()[2]  # the motion cue stood in for the missing gripper
    table = LeRobotDataset("someone/foreign", root=root).hf_dataset.with_format(None)
    motion = column(table, "prowam.anchor_motion")[:, 0]
    assert motion.sum() >= 1
    # the scripted arm pauses at grasp and at release: a motion anchor near each gripper event
    gt = GT["episodes"][0]
    t0 = json.loads((sample_dataset / PROWAM_META_FILE).read_text())["ingest"]["episodes"][0]["sync"]["t_start_ns"]
    events = [(ev["t_ns"] - t0) * FPS / 1e9 for ev in gt["gripper_events"]]
    anchors = np.flatnonzero(motion)
    for e in events:
        assert np.min(np.abs(anchors - e)) <= 8, (anchors, events)
