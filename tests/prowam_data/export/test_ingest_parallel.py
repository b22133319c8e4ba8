"""``--workers 2`` and datatrove's ``--executor local --tasks 2`` write the dataset a single process writes."""

from __future__ import annotations

import shutil
from pathlib import Path

import dill
import pytest
from dataset_compare import assert_same_dataset, episodes_of
from synthetic_logs import MAPPING, TYPES, episode_messages

from prowam_cli.main import main
from prowam_data.export import distributed
from prowam_data.export.distributed import ExecutorOptions, make_executors
from prowam_data.export.ingest import IngestError, IngestOptions, work_dir_for
from prowam_data.fsutil import exclusive_lock
from prowam_data.mapping import load_mapping
from prowam_data.readers import find_logs
from prowam_data.readers.logwriter import write_log


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six episodes of different lengths and tasks, ROS1 and MCAP."""
    root = tmp_path_factory.mktemp("parallel") / "logs"
    for i in range(6):
        fmt = "ros1" if i % 2 else "mcap"
        msgs = episode_messages(seconds=1.0 + 0.2 * i, task=f"task {i % 3}")
        topics = {m.topic for m in msgs}
        write_log(root / f"ep{i}{'.bag' if fmt == 'ros1' else '.mcap'}", fmt, {t: TYPES[t] for t in topics}, msgs)
    return root


@pytest.fixture(scope="module")
def mapping_file(logs: Path) -> Path:
    p = logs.parent / "mapping.toml"
    p.write_text(MAPPING)
    return p


@pytest.fixture(scope="module")
def reference(logs: Path, mapping_file: Path) -> Path:
    out = logs.parent / "reference"
    assert main(["ingest", str(logs), "--mapping", str(mapping_file), "--out", str(out), "--no-progress"]) == 0
    return out


def ingest_args(logs: Path, mapping: Path, out: Path, *extra: str) -> list[str]:
    return ["ingest", str(logs), "--mapping", str(mapping), "--out", str(out), "--no-progress", *extra]


def test_workers_2_equal_single_process(logs: Path, mapping_file: Path, reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "reference"  # same name: same repo id as the reference
    assert main(ingest_args(logs, mapping_file, out, "--workers", "2")) == 0
    assert_same_dataset(out, reference)
    assert episodes_of(out) == episodes_of(reference)


def test_datatrove_local_2_tasks_equal_single_process(
    logs: Path, mapping_file: Path, reference: Path, tmp_path: Path
) -> None:
    out = tmp_path / "reference"
    assert main(ingest_args(logs, mapping_file, out, "--executor", "local", "--tasks", "2")) == 0
    assert_same_dataset(out, reference)
    assert episodes_of(out) == episodes_of(reference)
    assert not work_dir_for(out).exists()  # the work dir, datatrove's logs inside it, is gone


def test_datatrove_rerun_skips_complete_shards(
    logs: Path, mapping_file: Path, reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = tmp_path / "logs"
    shutil.copytree(logs, src)
    found = find_logs([src])
    bad = 3  # a ROS1 bag, converted by task 1 (logs 1, 3, 5) after log 1
    assert found[bad].suffix == ".bag"
    original = found[bad].read_bytes()
    found[bad].write_bytes(original[: len(original) // 2])  # truncated: the index is gone
    out = tmp_path / "reference"
    args = ingest_args(src, mapping_file, out, "--executor", "local", "--tasks", "2", "--workers", "1")
    assert main(args) == 1  # tasks run one after the other, in this process
    shards = work_dir_for(out) / "shards"
    assert sorted(p.name for p in shards.iterdir()) == ["000000", "000001", "000002", "000004"]
    # the aggregate step refuses while logs are missing, and names them
    with pytest.raises(IngestError, match=r"2 of 6 logs are not converted yet \(first: .*ep3\.bag\)"):
        distributed.aggregate(out)
    found[bad].write_bytes(original)
    converted: list[int] = []
    real = distributed.ingest_one

    def spy(index: int, *rest: object) -> dict[str, object]:
        converted.append(index)
        return real(index, *rest)  # type: ignore[arg-type]

    monkeypatch.setattr(distributed, "ingest_one", spy)
    assert main(args) == 0
    assert converted == [3, 5]  # task 0 was complete; in task 1, log 1 was
    assert_same_dataset(out, reference)


def test_aggregate_by_hand(logs: Path, mapping_file: Path, reference: Path, tmp_path: Path) -> None:
    """What a Slurm run leaves for the aggregate job: finished shards, then ``--aggregate``."""
    out = tmp_path / "reference"
    ex = ExecutorOptions("local", tasks=3, workers=1)
    with exclusive_lock(out):
        distributed.prepare([logs], load_mapping(mapping_file), IngestOptions(out=out), ex)
    shard_exec, agg_exec = make_executors(out, ex)
    assert agg_exec is None
    shard_exec.run()
    assert not out.exists()
    assert main(["ingest", "--aggregate", "--out", str(out)]) == 0
    assert_same_dataset(out, reference)


def test_slurm_executors_built_without_submitting(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    ex = ExecutorOptions(
        "slurm", tasks=4, workers=2, partition="cpu", time="01:30:00", cpus_per_task=3, env_command="source /v/act"
    )
    shard_exec, agg_exec = make_executors(out, ex)
    assert shard_exec.world_size == 4 and agg_exec.world_size == 1
    assert agg_exec.depends is shard_exec  # the merge waits for every shard task (afterok)
    script = shard_exec.get_launch_file_contents(shard_exec.get_sbatch_args(4), "launch_pickled_pipeline x")
    for line in ("--partition=cpu", "--time=01:30:00", "--cpus-per-task=3", "--array=0-3%2", "source /v/act"):
        assert line in script, line
    assert str(out.parent / "ds.datatrove") in str(shard_exec.logging_dir.path)
    dill.loads(dill.dumps(shard_exec))  # what launch_job writes as executor.pik
    with pytest.raises(IngestError, match="needs --slurm-partition"):
        ExecutorOptions("slurm", tasks=2)


def test_tasks_needs_an_executor(
    logs: Path, mapping_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(ingest_args(logs, mapping_file, tmp_path / "ds", "--tasks", "2")) == 1
    assert "--tasks 2: needs --executor" in capsys.readouterr().err
