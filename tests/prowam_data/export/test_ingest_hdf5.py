"""HDF5 episode files written with h5py (ACT / ALOHA and robomimic / LIBERO layouts) ingest to
datasets whose state, action and frames are the source arrays."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from dataset_compare import decoded_frames
from hdf5_episodes import ACT_CAMS, ACT_MAPPING, ROBOMIMIC_MAPPING, ROBOMIMIC_TASK, write_act, write_robomimic

from prowam_cli.main import main
from prowam_data.constants import PROWAM_META_FILE


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def frames_table(root: Path) -> dict[str, np.ndarray]:
    tables = [pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))]
    out: dict[str, np.ndarray] = {}
    for col in ("observation.state", "action", "observation.velocity", "episode_index", "frame_index"):
        if col in tables[0].column_names:
            out[col] = np.concatenate([np.array(t.column(col).to_pylist()) for t in tables])
    return out


def video(root: Path, key: str) -> list[np.ndarray]:
    files = sorted((root / "videos" / key).rglob("*.mp4"))
    assert files, key
    return [f for p in files for f in decoded_frames(p)]


def ingest(src: list[Path], mapping_text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(mapping_text)
    out = tmp_path / "ds"
    rc = main(["ingest", *map(str, src), "--mapping", str(mapping), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    return out


@pytest.mark.parametrize("compress", [False, True], ids=["uint8", "jpeg"])
def test_act_episodes_ingest_to_their_arrays(
    tmp_path: Path, compress: bool, capsys: pytest.CaptureFixture[str]
) -> None:
    sources = [tmp_path / "act" / f"episode_{i}.hdf5" for i in range(2)]
    arrays = [write_act(p, steps=10 + i, compress=compress, seed=i) for i, p in enumerate(sources)]
    out = ingest(sources, ACT_MAPPING, tmp_path, capsys)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 50 and info["total_episodes"] == 2 and info["total_frames"] == 21
    table = frames_table(out)
    for col, name in (("observation.state", "/observations/qpos"), ("action", "/action")):
        want = np.concatenate([a[name] for a in arrays]).astype(np.float32)
        np.testing.assert_array_equal(table[col], want)
    np.testing.assert_array_equal(
        table["observation.velocity"], np.concatenate([a["/observations/qvel"] for a in arrays]).astype(np.float32)
    )
    for cam in ACT_CAMS:
        want = [im for a in arrays for im in a[f"/observations/images/{cam}"]]
        got = video(out, f"observation.images.{cam}")
        assert len(got) == len(want)
        worst = min(psnr(g, w) for g, w in zip(got, want, strict=True))
        assert worst >= 30, (cam, worst)
    meta = json.loads((out / PROWAM_META_FILE).read_text())
    assert [e["format"] for e in meta["ingest"]["episodes"]] == ["hdf5-act", "hdf5-act"]
    assert meta["ingest"]["episodes"][0]["action_source"] == "dataset /action"


def test_robomimic_demos_ingest_with_mask_flip_and_problem_info_task(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "libero" / "kitchen_demo.hdf5"
    demos = write_robomimic(src, lengths=(9, 11, 10), train=(0, 2))
    out = ingest([src], ROBOMIMIC_MAPPING, tmp_path, capsys)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 20  # the rate comes from env_args' control_freq
    assert info["total_episodes"] == 2  # mask/train: demo_0 and demo_2
    meta = json.loads((out / PROWAM_META_FILE).read_text())
    episodes = meta["ingest"]["episodes"]
    assert [e["source"] for e in episodes] == [f"{src}#demo_0", f"{src}#demo_2"]
    assert {e["task"] for e in episodes} == {ROBOMIMIC_TASK}
    assert [e["frames"] for e in episodes] == [9, 10]
    kept = [demos["demo_0"], demos["demo_2"]]
    table = frames_table(out)
    want_state = np.concatenate([np.hstack([d["obs/joint_states"], d["obs/gripper_states"]]) for d in kept])
    np.testing.assert_array_equal(table["observation.state"], want_state.astype(np.float32))
    np.testing.assert_array_equal(table["action"], np.concatenate([d["actions"] for d in kept]).astype(np.float32))
    assert episodes[0]["features"]["observation.state"]["names"] == [f"j{i}" for i in range(1, 8)] + [
        "finger_l",
        "finger_r",
    ]
    got = video(out, "observation.images.agentview")
    want = [im for d in kept for im in d["obs/agentview_rgb"]]  # upright: flip = "vertical" undid the storage
    assert len(got) == len(want)
    assert min(psnr(g, w) for g, w in zip(got, want, strict=True)) >= 30
    assert psnr(got[0], want[0][::-1]) < 30  # ... which stored them upside down (the check above is not vacuous)


def test_success_only_skips_failed_demos(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "demos.hdf5"
    write_robomimic(src, lengths=(6, 7, 8), train=(0, 1, 2), libero=False, success=(True, False, True))
    text = ROBOMIMIC_MAPPING.replace('mask = "train"', "success_only = true").replace(
        'source = "attribute"\nkey = "problem_info.language_instruction"', 'source = "fixed"\ntext = "lift"'
    )
    out = ingest([src], text, tmp_path, capsys)
    meta = json.loads((out / PROWAM_META_FILE).read_text())
    eps = meta["ingest"]["episodes"]
    assert [e["source"] for e in eps] == [f"{src}#demo_0", f"{src}#demo_2"]
    assert all(e["part"]["success"] is True for e in eps)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])


def _mismatch(path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["action"]
        f.create_dataset("action", data=np.zeros((4, 14)))


def _wrong_shape(path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["observations/images/top"]
        f.create_dataset("observations/images/top", data=np.zeros((8, 4), np.float32))


BAD_INPUT = {
    "truncated": (_truncate, ACT_MAPPING, r"truncated or corrupt HDF5 file"),
    "mismatched lengths": (_mismatch, ACT_MAPPING, r"different lengths \(rows: /action 4"),
    "wrong shape": (_wrong_shape, ACT_MAPPING, r"/observations/images/top is not an image topic"),
    "missing key": (lambda p: None, ACT_MAPPING.replace("/observations/qvel", "/observations/effort"), r"not in the"),
    "no rate": (lambda p: None, ACT_MAPPING.replace("rate_hz = 50", ""), r"records no rate .* \[hdf5\] rate_hz"),
    "no demos left": (None, ROBOMIMIC_MAPPING.replace('"train"', '"valid"'), r"no demo left of 2 after"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUT))
def test_bad_hdf5_fails_with_one_line_and_keeps_what_was_there(
    tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    damage, mapping_text, match = BAD_INPUT[case]
    src = tmp_path / "in" / "episode_0.hdf5"
    if damage is None:
        write_robomimic(src, lengths=(4, 5), train=(0, 1))
        with h5py.File(src, "a") as f:  # an empty mask/valid
            del f["mask/valid"]
            f["mask"].create_dataset("valid", data=np.array([], dtype="S8"))
    else:
        write_act(src, steps=8)
        damage(src)
    mapping = tmp_path / "m.toml"
    mapping.write_text(mapping_text)
    out = tmp_path / "ds"
    out.mkdir()
    (out / "earlier.txt").write_text("an earlier dataset")
    rc = main(["ingest", str(src), "--mapping", str(mapping), "--out", str(out), "--overwrite"])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert len(err.splitlines()) == 1 and str(src) in err, err
    assert re.search(match, err), err
    assert (out / "earlier.txt").read_text() == "an earlier dataset"
    assert not list(tmp_path.glob(".ds.*"))  # no work directory left behind
