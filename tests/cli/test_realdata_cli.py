"""Every real log under shared/realdata: inspect and --scaffold work, counts match
rosbag2's metadata.yaml, and ingest gives a dataset or a one-line error naming what the
mapping is missing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from prowam_cli.main import main

REPO = Path(__file__).resolve().parents[2]
REALDATA = REPO / ".." / "shared" / "realdata"
SAMPLE_MAPPING = REPO / "sample_data" / "mapping.toml"


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    if not REALDATA.is_dir():
        pytest.skip(f"{REALDATA} not present")
    dst = tmp_path_factory.mktemp("realdata") / "realdata"
    shutil.copytree(REALDATA, dst)
    found = sorted(dst.glob("ros1-*/*.bag")) + sorted(p.parent for p in dst.glob("ros2-*/*/metadata.yaml"))
    assert len(found) >= 9
    return found


def test_inspect_counts_equal_metadata(logs: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    for log in logs:
        assert main(["inspect", str(log), "--json"]) == 0, log
        summary = json.loads(capsys.readouterr().out)
        counts = {t["name"]: t["count"] for t in summary["topics"]}
        assert counts and summary["kind"] == "log"
        if log.is_dir():
            meta = yaml.safe_load((log / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
            want = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
            assert counts == want, log.name
            assert summary["messages"] == meta["message_count"], log.name
        else:
            assert all(n > 0 for n in counts.values())


def test_scaffold_then_ingest(logs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for log in logs:
        assert main(["ingest", "--scaffold", str(log)]) == 0, log
        text = capsys.readouterr().out
        assert text.startswith("# prowam mapping scaffolded from")
        mapping = tmp_path / f"{log.name}.toml"
        mapping.write_text(text)
        out = tmp_path / f"ds_{log.name}"
        rc = main(["ingest", str(log), "--mapping", str(mapping), "--out", str(out)])
        err = capsys.readouterr().err.strip()
        if rc == 0:
            assert (out / "meta" / "info.json").exists()
            continue
        # these logs hold no robot streams: the error says what the mapping lacks
        assert rc == 1 and len(err.splitlines()) == 1, err
        assert "maps no numeric stream" in err and str(mapping) in err
        assert not out.exists()


def test_sample_mapping_names_missing_topics(
    logs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for log in logs:
        out = tmp_path / f"ds_{log.name}"
        assert main(["ingest", str(log), "--mapping", str(SAMPLE_MAPPING), "--out", str(out)]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert str(log) in err and "not in log: " in err and "/joint_states" in err
        assert not out.exists() and not (tmp_path / f".ds_{log.name}.prowam-ingest").exists()
