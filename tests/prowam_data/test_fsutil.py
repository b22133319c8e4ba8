"""Directory swaps and one-writer locks."""

from __future__ import annotations

from pathlib import Path

import pytest

from prowam_data import fsutil
from prowam_data.fsutil import LockedError, exclusive_lock, lock_path_for, replace_dir


def make(path: Path, text: str) -> Path:
    path.mkdir()
    (path / "f.txt").write_text(text)
    return path


@pytest.mark.parametrize("atomic", [True, False])
def test_replace_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, atomic: bool) -> None:
    if not atomic:
        monkeypatch.setattr(fsutil, "_exchange", lambda a, b: False)
    target = make(tmp_path / "ds", "old")
    new = make(tmp_path / "new", "new")
    replace_dir(new, target, tmp_path / "aside")
    assert (target / "f.txt").read_text() == "new"
    assert not new.exists() and not (tmp_path / "aside").exists()
    # to a target that does not exist yet
    replace_dir(make(tmp_path / "new2", "x"), tmp_path / "fresh", tmp_path / "aside")
    assert (tmp_path / "fresh" / "f.txt").read_text() == "x"


def test_lock_refuses_second_holder_and_cleans_up(tmp_path: Path) -> None:
    target = tmp_path / "ds"
    with exclusive_lock(target):
        with pytest.raises(LockedError, match=r"another prowam process \(pid \d+\)"):
            with exclusive_lock(target):
                pass
    assert not lock_path_for(target).exists()
    with exclusive_lock(target):  # free again
        pass


def test_lock_file_removed_after_a_failure(tmp_path: Path) -> None:
    target = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="boom"), exclusive_lock(target):
        raise RuntimeError("boom")
    assert not lock_path_for(target).exists()
