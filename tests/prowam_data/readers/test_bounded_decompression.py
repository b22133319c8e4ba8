"""zstd bombs: rosbag2 bags whose storage (file mode) or messages (message mode) decompress past the limit."""

from __future__ import annotations

import sqlite3
import tempfile
from pathlib import Path

import pytest
from synthetic_logs import TYPES, episode_messages

from prowam_cli.main import main
from prowam_data.readers import ReaderError, bounded, open_log
from prowam_data.readers.logwriter import write_log

try:
    from compression import zstd  # Python >= 3.14
except ImportError:
    from backports import zstd

LIMIT = 8 << 20  # 8 MiB for these tests
BOMB_BYTES = 64 << 20  # what the bomb inflates to


@pytest.fixture
def scratch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """tempfile's directory, empty, and the decompression limit lowered to LIMIT."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    monkeypatch.setenv(bounded.MAX_DECOMPRESSED_ENV, str(LIMIT))
    return tmp


def zstd_bag(tmp_path: Path, mode: str) -> Path:
    msgs = episode_messages(0.5)
    topics = {m.topic for m in msgs}
    bag = tmp_path / f"bag_{mode}"
    return write_log(bag, "ros2-sqlite3", {t: ty for t, ty in TYPES.items() if t in topics}, msgs, compression=mode)


def bomb(declared: bool) -> bytes:
    """64 MiB of zeros as zstd: one-shot compression declares the size in the frame header, streaming does not."""
    if declared:
        return zstd.compress(bytes(BOMB_BYTES))
    comp = zstd.ZstdCompressor()
    return b"".join(comp.compress(bytes(1 << 20)) for _ in range(BOMB_BYTES >> 20)) + comp.flush()


def test_a_file_mode_bag_reads_and_leaves_nothing(tmp_path: Path, scratch: Path) -> None:
    bag = zstd_bag(tmp_path, "file")
    with open_log(bag) as reader:
        assert list(scratch.iterdir()), "the storage is decompressed into the temporary directory"
        assert sum(1 for _ in reader.messages(["/joint_states"])) == 26
    assert not list(scratch.iterdir())


@pytest.mark.parametrize("declared", [True, False], ids=["declared-size", "streamed"])
def test_file_mode_bomb_fails_with_one_line_and_no_temporary_files(
    tmp_path: Path, scratch: Path, declared: bool, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = zstd_bag(tmp_path, "file")
    (storage,) = bag.glob("*.zstd")
    data = bomb(declared)
    assert len(data) < 64 << 10  # a small file ...
    storage.write_bytes(data)  # ... that decompresses past the limit
    mapping = tmp_path / "m.toml"
    mapping.write_text(
        '[dataset]\nfps = 10\n[task]\ntext = "x"\n[features."observation.state"]\ntopic = "/joint_states"\n'
    )
    out = tmp_path / "ds"
    rc = main(["ingest", str(bag), "--mapping", str(mapping), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    want = "declares 67108864 bytes decompressed" if declared else "decompresses to more than the decompression limit"
    assert str(bag) in err and want in err, err
    assert not list(scratch.iterdir()), "temporary files left behind"
    assert not out.exists()
    rc = main(["inspect", str(bag)])
    assert rc == 1 and want in capsys.readouterr().err
    assert not list(scratch.iterdir())


def test_free_space_bounds_the_decompression(tmp_path: Path, scratch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = zstd_bag(tmp_path, "file")
    (storage,) = bag.glob("*.zstd")
    storage.write_bytes(bomb(declared=False))
    monkeypatch.setenv(bounded.MAX_DECOMPRESSED_ENV, str(1 << 40))
    real = bounded.shutil.disk_usage

    def small_disk(path: str | Path) -> object:
        usage = real(path)
        return type(usage)(usage.total, usage.used, bounded.FREE_SPACE_MARGIN_BYTES + (4 << 20))

    monkeypatch.setattr(bounded.shutil, "disk_usage", small_disk)
    with pytest.raises(ReaderError, match=r"decompresses to more than the free space allows \(4194304 bytes\)"):
        open_log(bag)
    assert not list(scratch.iterdir())


def test_message_mode_bomb(tmp_path: Path, scratch: Path) -> None:
    bag = zstd_bag(tmp_path, "message")
    (db3,) = bag.glob("*.db3")
    with sqlite3.connect(db3) as db:
        db.execute("UPDATE messages SET data = ? WHERE id = (SELECT MIN(id) FROM messages)", (bomb(declared=False),))
    with (
        open_log(bag) as reader,
        pytest.raises(ReaderError, match=r"a message on .* decompresses to more than 8388608"),
    ):
        list(reader.messages([t.name for t in reader.topics()]))


def test_limit_must_be_a_number(tmp_path: Path, scratch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(bounded.MAX_DECOMPRESSED_ENV, "lots")
    with pytest.raises(bounded.DecompressionLimitError, match=r"PROWAM_MAX_DECOMPRESSED_BYTES = 'lots' is not"):
        bounded.max_decompressed_bytes()
