"""The HDF5 reader: layouts recognised by content, rows as records, and one-line errors for bad files."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from hdf5_episodes import ROBOMIMIC_TASK, write_act, write_robomimic

from prowam_data.readers import ArrayRecord, Hdf5Reader, ImageRecord, ReaderError, decode_image, detect_format, open_log
from prowam_data.readers.detect import find_logs


def test_detected_by_content_and_found_in_directories(tmp_path: Path) -> None:
    act = tmp_path / "logs" / "episode_0.hdf5"
    write_act(act, steps=4)
    odd = tmp_path / "logs" / "renamed.bag"  # an HDF5 file by content, whatever its name
    odd.write_bytes(act.read_bytes())
    assert detect_format(act) == "hdf5" and detect_format(odd) == "hdf5"
    assert find_logs([tmp_path / "logs"]) == [act, odd]


def test_act_rows_are_records_at_the_given_rate(tmp_path: Path) -> None:
    path = tmp_path / "episode_0.hdf5"
    arrays = write_act(path, steps=5)
    with open_log(path, rate_hz=50) as reader:
        assert reader.format == "hdf5-act"
        topics = {t.name: t for t in reader.topics()}
        assert set(topics) == {"/action", "/observations/qpos", "/observations/qvel"} | {
            f"/observations/images/{c}" for c in ("left_wrist", "top")
        }
        assert topics["/action"].count == 5 and topics["/action"].rate_hz == pytest.approx(50)
        assert reader.metadata()["sim"] == "True"
        recs = list(reader.messages(["/observations/qpos", "/observations/images/top"]))
    assert len(recs) == 10
    qpos = [r for r in recs if isinstance(r, ArrayRecord)]
    np.testing.assert_array_equal(np.stack([r.values for r in qpos]), arrays["/observations/qpos"])
    assert [r.t_ns for r in qpos] == [k * 20_000_000 for k in range(5)]
    img = next(r for r in recs if isinstance(r, ImageRecord))
    np.testing.assert_array_equal(decode_image(img), arrays["/observations/images/top"][0])


def test_robomimic_demos_mask_and_flattened_attributes(tmp_path: Path) -> None:
    path = tmp_path / "demo.hdf5"
    write_robomimic(path, lengths=(3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13), train=(0, 10))
    with Hdf5Reader(path) as reader:
        assert reader.format == "hdf5-robomimic" and reader.rate_hz == 20
        assert reader.demos()[:3] == ["demo_0", "demo_1", "demo_2"] and reader.demos()[-1] == "demo_10"
        assert reader.demos("train") == ["demo_0", "demo_10"]
        assert reader.success() is None
        with pytest.raises(ReaderError, match=r"no mask/test \(\[hdf5\] mask; the file has: train, valid\)"):
            reader.demos("test")
    with Hdf5Reader(path, demo="demo_10") as reader:
        meta = reader.metadata()
        assert meta["problem_info.language_instruction"] == ROBOMIMIC_TASK
        assert meta["env_args.env_kwargs.control_freq"] == "20"
        assert meta["num_samples"] == "13" and meta["demo"] == "demo_10"
        assert {t.name for t in reader.topics() if t.supported} >= {"actions", "obs/agentview_rgb", "obs/joint_states"}
        assert sum(1 for _ in reader.messages(["actions"])) == 13


def test_libero_instruction_given_as_a_list_of_words(tmp_path: Path) -> None:
    path = tmp_path / "demo.hdf5"
    write_robomimic(path, lengths=(3,), train=(0,))
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": ["open", "the", "drawer"]})
    with Hdf5Reader(path) as reader:
        assert reader.metadata()["problem_info.language_instruction"] == "open the drawer"


def _mismatched(path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["action"]
        f.create_dataset("action", data=np.zeros((3, 14)))


def _bad_compress_len(path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["compress_len"]
        f.create_dataset("compress_len", data=np.zeros((1, 6)))


def _overlong_compress_len(path: Path) -> None:
    with h5py.File(path, "a") as f:
        f["compress_len"][1, 2] = 10**6  # row 1: "top", the second camera in name order


def _five_channels(path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["observations/images/top"]
        f.create_dataset("observations/images/top", data=np.zeros((6, 4, 4, 5), np.uint8))


def _strings(path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["action"]
        f.create_dataset("action", data=np.array([b"x"] * 6))


BAD_ACT = {
    "mismatched lengths": (_mismatched, ["/action", "/observations/qpos"], r"different lengths \(rows: /action 3"),
    "compress_len shape": (_bad_compress_len, ["/observations/images/top"], r"/compress_len has shape \[1, 6\]"),
    "compress_len too long": (_overlong_compress_len, ["/observations/images/top"], r"lengths outside 1\.\."),
    "wrong image shape": (_five_channels, ["/observations/images/top"], r"neither numeric rows nor images"),
    "string rows": (_strings, ["/action"], r"/action \(\|S1, shape \[6\]\) is neither"),
    "missing dataset": (
        lambda p: None,
        ["/observations/effort"],
        r"dataset\(s\) not in the file: /observations/effort",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_ACT))
def test_bad_act_files_fail_with_one_line(tmp_path: Path, case: str) -> None:
    path = tmp_path / "episode_0.hdf5"
    write_act(path, steps=6, compress=case.startswith("compress"))
    damage, topics, match = BAD_ACT[case]
    damage(path)
    with pytest.raises(ReaderError, match=match) as info, open_log(path, rate_hz=50) as reader:
        list(reader.messages(topics))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_truncated_and_foreign_hdf5_files(tmp_path: Path) -> None:
    path = tmp_path / "episode_0.hdf5"
    write_act(path, steps=6)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReaderError, match=r"episode_0\.hdf5: truncated or corrupt HDF5 file"):
        open_log(path)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.create_dataset("weights", data=np.zeros(3))
    with pytest.raises(ReaderError, match=r"other\.h5: HDF5 file in no known layout .* it has: weights"):
        open_log(other)


def test_no_rate_and_declared_size_over_the_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "episode_0.hdf5"
    write_act(path, steps=6)
    with open_log(path) as reader, pytest.raises(ReaderError, match=r"records no rate .* set \[hdf5\] rate_hz"):
        reader.messages(["/action"])
    monkeypatch.setenv("PROWAM_MAX_DECOMPRESSED_BYTES", "1000")
    with open_log(path, rate_hz=50) as reader:
        with pytest.raises(ReaderError, match=r"declares 1344 bytes of rows, over the decompression limit of 1000"):
            reader.messages(["/action", "/observations/qpos"])
        assert sum(1 for _ in reader.messages(["/action"])) == 6  # 672 bytes: within the limit


def test_gzip_bomb_is_refused_before_reading(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A few kilobytes of gzip that would inflate to 1.6 GB of image rows."""
    path = tmp_path / "bomb.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("action", shape=(2000, 2), dtype="f8", fillvalue=0.0)
        img = f.create_dataset(
            "observations/images/top",
            shape=(2000, 480, 560, 3),
            dtype="u1",
            chunks=(1, 480, 560, 3),
            compression="gzip",
        )
        img[0] = 0  # one chunk written; the rest are the fill value
    assert path.stat().st_size < 200_000
    monkeypatch.setenv("PROWAM_MAX_DECOMPRESSED_BYTES", str(1 << 30))
    with open_log(path, rate_hz=10) as reader:
        with pytest.raises(ReaderError, match=r"bomb\.hdf5: the file declares 1612832000 bytes of rows, over the"):
            reader.messages(["/action", "/observations/images/top"])


def test_directory_search_skips_hdf5_files_of_no_known_layout(tmp_path: Path) -> None:
    act = tmp_path / "logs" / "episode_0.hdf5"
    write_act(act, steps=3)
    weights = tmp_path / "logs" / "policy_weights.h5"
    with h5py.File(weights, "w") as f:
        f.create_dataset("layer0/kernel", data=np.zeros((2, 2)))
    assert find_logs([tmp_path / "logs"]) == [act]
    assert find_logs([weights]) == [weights]  # named explicitly: kept (its reader then says why it cannot be read)


def test_compress_len_in_another_camera_order_still_decodes(tmp_path: Path) -> None:
    """ALOHA writes compress_len rows in its task config's camera order; a padded row decodes all the same."""
    path = tmp_path / "episode_0.hdf5"
    arrays = write_act(path, steps=4, compress=True)
    with h5py.File(path, "a") as f:
        table = f["compress_len"][()]
        assert (table[0] != table[1]).any()  # the swap below changes what each camera is cut to
        f["compress_len"][...] = table[::-1]
    with open_log(path, rate_hz=50) as reader:
        for cam in ("left_wrist", "top"):
            images = [decode_image(r) for r in reader.messages([f"/observations/images/{cam}"])]
            np.testing.assert_array_equal(np.stack(images), arrays[f"/observations/images/{cam}"])


def test_stamps_only_images_are_not_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "episode_0.hdf5"
    arrays = write_act(path, steps=5)
    with open_log(path, rate_hz=50) as reader:
        read: list[str] = []
        blocks = reader._blocks  # noqa: SLF001 - counting the dataset reads
        monkeypatch.setattr(reader, "_blocks", lambda d: (read.append(d.name), blocks(d))[1])
        recs = list(reader.messages(["/action", "/observations/images/top"], stamps_only=["/observations/images/top"]))
    assert read == ["/action"]
    images = [r for r in recs if isinstance(r, ImageRecord)]
    assert [r.t_ns for r in images] == [k * 20_000_000 for k in range(5)]
    assert all(r.data == b"" and (r.width, r.height) == (32, 24) for r in images)
    np.testing.assert_array_equal(np.stack([r.values for r in recs if isinstance(r, ArrayRecord)]), arrays["/action"])
