"""The in-suite fuzz run: mutated ROS1 bags, rosbag2 sqlite3 / mcap dirs and MCAP files.

Each case is built from a real log (sample_data episodes, shared/realdata when present),
then read in full (open_log, topics, metadata, every supported topic, decode_image on
images) under an alarm and an address-space limit. Only ReaderError may escape, with a
one-line message naming the log. The long run is ``tests/fuzz/run_fuzz.py`` (see ``docs/longer_runs.md``).
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import pytest
from harness import Outcome, image_cases, plan, run_case
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mutators import MUTATORS, Case, SeedLog, mutators_for

MIN_CASES = 2000
TARGET_CASES = 2050
BOUNDARIES_PER_SEED = 60
IMAGE_CASES = 120
HYPOTHESIS_CASES = 80
MASTER_SEED = 20240601
GROUPS = ("ros1", "ros2-sqlite3", "mcap")

RUN: Counter[str] = Counter()  # cases run per group, for test_total_cases


def group_of(seed: SeedLog) -> str:
    if seed.fmt == "ros1":
        return "ros1"
    # the sample's zstd file-mode rosbag2 dirs hold sqlite3 storage
    return "ros2-sqlite3" if seed.fmt == "ros2" and seed.storage in ("sqlite3", "zstd") else "mcap"


def suite_plan(seeds: dict[str, SeedLog]) -> dict[str, list[Case]]:
    """Cases per group: record-boundary truncations, then random mutations sized so that the
    suite reaches TARGET_CASES in all (more per seed log when realdata is absent)."""
    key = tuple(sorted(seeds))
    if key in _PLANS:
        return _PLANS[key]
    logs = [seeds[n] for n in key]
    boundary = plan(logs, per_seed=0, seed=MASTER_SEED, boundaries_per_seed=BOUNDARIES_PER_SEED)
    rest = TARGET_CASES - len(boundary) - IMAGE_CASES - HYPOTHESIS_CASES
    per_seed = max(30, math.ceil(rest / len(logs)))
    cases = boundary + plan(logs, per_seed=per_seed, seed=MASTER_SEED + 1, boundaries_per_seed=0)
    groups: dict[str, list[Case]] = {g: [] for g in GROUPS}
    for case in cases:
        groups[group_of(seeds[case.seed_log])].append(case)
    _PLANS[key] = groups
    return groups


_PLANS: dict[tuple[str, ...], dict[str, list[Case]]] = {}


def report(failures: list[Outcome]) -> str:
    kinds = Counter(f.result for f in failures)
    lines = [f"{len(failures)} unhandled: {dict(kinds)}"]
    for f in failures[:5]:
        lines += [f"--- {f.case}", f"    mutation: {f.detail}", f.message]
    return "\n".join(lines)


def run_all(cases: list[Case], seeds: dict[str, SeedLog], work: Path, group: str) -> list[Outcome]:
    failures = []
    for case in cases:
        out = run_case(case, seeds, work)
        RUN[group] += 1
        if out.failed:
            failures.append(out)
    return failures


@pytest.mark.parametrize("group", GROUPS)
def test_mutated_logs_end_in_records_or_reader_error(
    group: str, fuzz_seeds: dict[str, SeedLog], fuzz_work: Path
) -> None:
    cases = suite_plan(fuzz_seeds)[group]
    assert cases, f"no seed logs for {group}"
    assert {c.mutator for c in cases} >= {"truncate_boundary", "bit_flip", "huge_length", "shuffle_records"}
    failures = run_all(cases, fuzz_seeds, fuzz_work, group)
    if failures:
        pytest.fail(report(failures), pytrace=False)


def test_bad_images_end_in_records_or_reader_error(fuzz_seeds: dict[str, SeedLog], fuzz_work: Path) -> None:
    failures = run_all(image_cases(IMAGE_CASES, MASTER_SEED), fuzz_seeds, fuzz_work, "images")
    if failures:
        pytest.fail(report(failures), pytrace=False)


@settings(
    max_examples=HYPOTHESIS_CASES,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_hypothesis_picks_cases(data: st.DataObject, fuzz_seeds: dict[str, SeedLog], fuzz_work: Path) -> None:
    name = data.draw(st.sampled_from(sorted(fuzz_seeds)), label="seed log")
    seed = fuzz_seeds[name]
    mutator = data.draw(st.sampled_from(mutators_for(seed)), label="mutator")
    case = Case(name, mutator, data.draw(st.integers(0, 2**32 - 1), label="seed"))
    if mutator == "truncate_boundary":
        case = Case(name, mutator, case.seed, data.draw(st.integers(0, 10_000), label="index"))
    out = run_case(case, fuzz_seeds, fuzz_work)
    RUN["hypothesis"] += 1
    if out.failed:
        pytest.fail(report([out]), pytrace=False)


def test_every_mutator_is_planned(fuzz_seeds: dict[str, SeedLog]) -> None:
    planned = {c.mutator for cases in suite_plan(fuzz_seeds).values() for c in cases} | {"bad_images"}
    missing = set(MUTATORS) - planned
    if missing == {"sqlite_tables"} and not any(s.storage == "sqlite3" for s in fuzz_seeds.values()):
        missing = set()
    assert not missing


def test_total_cases(fuzz_seeds: dict[str, SeedLog]) -> None:
    """Runs last in this module: at least MIN_CASES mutated inputs over ROS1, ROS2 sqlite3 and MCAP."""
    if not all(RUN[g] for g in (*GROUPS, "images", "hypothesis")):
        pytest.skip("only part of the fuzz run was selected")
    total = sum(RUN.values())
    print(f"fuzz cases run: {total} {dict(RUN)}")
    assert total >= MIN_CASES, dict(RUN)
    assert all(RUN[g] >= 200 for g in GROUPS), dict(RUN)
