"""The in-suite fuzz run of HDF5 episode files and decompression bombs (see hdf5_cases.py).

Each case is read in full under the harness's alarm and address-space limit; only a
ReaderError with a one-line message naming the file may escape, and no case may leave a
temporary directory behind. Bombs run under a decompression limit of ``BOMB_LIMIT``.
"""

from __future__ import annotations

import shutil
import tempfile
import traceback
from collections import Counter
from pathlib import Path

import pytest
from harness import check_message, guarded
from hdf5_cases import (
    BOMB_LIMIT,
    BOMB_MUTATORS,
    HDF5_MUTATORS,
    H5Case,
    build_h5_case,
    exercise_any,
    plan_cases,
    write_seeds,
)

from prowam_data.readers import ReaderError
from prowam_data.readers.bounded import MAX_DECOMPRESSED_ENV

PER_MUTATOR = 25  # 3 HDF5 seed files x 6 mutators x 25, plus 25 of each bomb: 500 cases
MASTER_SEED = 20261217


@pytest.fixture(scope="module")
def h5_seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_seeds(tmp_path_factory.mktemp("h5-seeds"))


def run_h5_case(case: H5Case, seeds: dict[str, Path], work: Path) -> tuple[str, str]:
    """(outcome, detail): "records", "reader_error", or the failing exception / leftover."""
    out = work / "case"
    shutil.rmtree(out, ignore_errors=True)
    detail = ""
    try:
        path, detail = build_h5_case(case, seeds, out)
        with guarded():
            try:
                exercise_any(path, check_message)
            except ReaderError as err:
                check_message(err, path)
                return "reader_error", detail
        return "records", detail
    except KeyboardInterrupt:
        raise
    except BaseException as err:  # noqa: BLE001 - every other exception is the finding
        return type(err).__name__, f"{detail}\n{''.join(traceback.format_exception(err, limit=-6))}"
    finally:
        shutil.rmtree(out, ignore_errors=True)


@pytest.mark.parametrize("mutators", [HDF5_MUTATORS, BOMB_MUTATORS], ids=["hdf5", "bombs"])
def test_mutated_hdf5_and_bombs_end_in_records_or_reader_error(
    mutators: tuple[str, ...], h5_seeds: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    monkeypatch.setenv(MAX_DECOMPRESSED_ENV, str(BOMB_LIMIT))
    cases = [c for c in plan_cases(PER_MUTATOR, MASTER_SEED) if c.mutator in mutators]
    outcomes: Counter[str] = Counter()
    failures = []
    for case in cases:
        result, detail = run_h5_case(case, h5_seeds, tmp_path / "work")
        if result not in ("records", "reader_error"):
            failures.append(f"--- {case}: {result}\n{detail}")
        elif leftover := list(scratch.iterdir()):
            failures.append(f"--- {case}: left {leftover} behind ({detail})")
            for p in leftover:
                shutil.rmtree(p, ignore_errors=True)
        outcomes[f"{case.mutator}:{result}"] += 1
    print(f"hdf5 fuzz: {len(cases)} cases {dict(sorted(outcomes.items()))}")
    if failures:
        pytest.fail(f"{len(failures)} of {len(cases)} cases failed\n" + "\n".join(failures[:5]), pytrace=False)
    if mutators == BOMB_MUTATORS:
        assert outcomes["zstd_bomb:reader_error"] >= PER_MUTATOR - 3  # (the garbage-after cases may read)
        assert outcomes["hdf5_bomb:reader_error"] == PER_MUTATOR
    else:
        assert outcomes.keys() >= {f"{m}:reader_error" for m in HDF5_MUTATORS}
