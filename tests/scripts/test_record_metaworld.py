"""The Meta-World recorder: an expert episode logged as MCAP, ingested, labelled; prowam's end-effector
positions (Pinocchio FK of the logged joints) equal MuJoCo's position of the same site while recording."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from prowam_cli.main import main
from prowam_data.constants import EE_POS, INTERACTION

pytest.importorskip("metaworld")
mujoco = pytest.importorskip("mujoco")

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import record_metaworld as rec  # noqa: E402


def test_recorded_demonstration_ingests_and_its_fk_matches_the_simulator(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    site_xpos: list[np.ndarray] = []
    joint_positions = rec.joint_positions

    def spy(env):  # noqa: ANN001, ANN202 (each step's joints are read once, before the action)
        inner = env._env
        sid = mujoco.mj_name2id(inner.model, mujoco.mjtObj.mjOBJ_SITE, "endEffector")
        site_xpos.append(inner.data.site_xpos[sid].copy())
        return joint_positions(env)

    monkeypatch.setattr(rec, "joint_positions", spy)
    logs = tmp_path / "logs"
    assert rec.main(["--task", "pick-place-v3", "--episodes", "1", "--seed", "0", "--out", str(logs)]) == 0
    summary = json.loads((logs / "record_summary.json").read_text())
    assert summary["kept"] == 1 and summary["steps_min"] == len(site_xpos)
    (mcap,) = logs.glob("*.mcap")
    assert mcap.name == "pick-place-v3_seed00000.mcap"
    ds = tmp_path / "ds"
    mapping = REPO / "configs" / "metaworld" / "mapping.toml"
    assert main(["ingest", str(logs), "--mapping", str(mapping), "--out", str(ds), "--no-progress"]) == 0
    labels = REPO / "configs" / "metaworld" / "labels.toml"
    assert main(["label-gates", str(ds), "--config", str(labels), "--no-plots"]) == 0
    table = pq.read_table(next((ds / "data").rglob("*.parquet")))
    assert table.num_rows == len(site_xpos)  # one frame per 80 Hz step
    ee = np.stack(table.column(EE_POS).to_numpy(zero_copy_only=False)).astype(np.float64)  # (T, 3)
    np.testing.assert_allclose(ee, np.stack(site_xpos), atol=1e-6)  # float32 storage
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False))
    assert state.shape == (len(site_xpos), 4)  # the evaluator's agent_pos
    assert np.ptp(ee[:, 2]) > 0.02  # the hand moved: the check is not on a still arm
    c = np.stack(table.column(INTERACTION).to_numpy(zero_copy_only=False)).ravel()
    assert 0.2 < c.mean() < 0.6 and c[0] == 0 and c[-1] == 0  # one window around the grasp; approach, transport apart


def test_unknown_task_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert rec.main(["--task", "pick-place-v9", "--episodes", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("record_metaworld: unknown Meta-World task 'pick-place-v9'") and "\n" not in err


def test_a_rerun_goes_on_where_the_last_run_stopped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recorded: list[int] = []

    def fake_episode(env, seed, max_steps, quality):  # noqa: ANN001, ANN202 (the expert fails on even seeds)
        recorded.append(seed)
        return [], seed % 2 == 1, 50 + seed

    monkeypatch.setattr(rec, "record_episode", fake_episode)
    monkeypatch.setattr(rec, "make_env", lambda task: type("Env", (), {"close": lambda self: None})())
    out = tmp_path / "logs"
    argv = ["--task", "pick-place-v3", "--seed", "10", "--out", str(out)]
    assert rec.main([*argv, "--episodes", "2"]) == 0
    assert recorded == [10, 11, 12, 13]
    assert rec.main([*argv, "--episodes", "2"]) == 0 and recorded == [10, 11, 12, 13]  # nothing left to do
    (out / "pick-place-v3_seed00013.mcap").unlink()  # a kept log deleted: that seed is recorded again
    assert rec.main([*argv, "--episodes", "3"]) == 0
    assert recorded == [10, 11, 12, 13, 13, 14, 15]
    summary = json.loads((out / "record_summary.json").read_text())
    assert (summary["kept"], summary["failed_seeds"], summary["seeds"]) == (3, [10, 12, 14], [10, 15])
    assert summary["steps_min"] == 61 and summary["steps_max"] == 65
    assert sorted(p.name for p in out.glob("*.mcap*")) == [f"pick-place-v3_seed000{s}.mcap" for s in (11, 13, 15)]


def test_a_rerun_into_another_tasks_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / rec.LEDGER).write_text(json.dumps({"task": "shelf-place-v3", "first_seed": 0, "outcomes": {}}))
    assert rec.main(["--task", "pick-place-v3", "--episodes", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "recorded task 'shelf-place-v3' from seed 0, asked for 'pick-place-v3'" in err and "\n" not in err
