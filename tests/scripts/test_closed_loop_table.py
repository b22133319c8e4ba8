"""scripts/closed_loop_table.py on tiny configs: a row trains, evaluates and lands in the table; a rerun skips it."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import closed_loop_table  # noqa: E402
from wam_helpers import short_env  # noqa: E402

WAM_TOML = """
[model]
dim = 16
heads = 2
layers = 3
action_horizon = 4
future_frames = 2
frame_stride = 2
image_size = [32, 32]
latent = "pooled_pixels"
latent_resolution = 8
latent_patch = 4
[model.hpim]
dim = 8
heads = 2
[model.flow]
infer_steps = 2
[train]
steps = 4
batch_size = 4
warmup_steps = 0
checkpoint_every = 2
log_every = 1
"""


def table_args(stage1: tuple[Path, Path], tmp_path: Path, rows: str, *extra: str) -> tuple[Path, Path, Path, list[str]]:
    """(dataset, stage-1 run, table folder, the script's arguments) for ``rows`` on a tiny stage 1 and WAM_TOML."""
    root, progress = stage1
    config = tmp_path / "wam.toml"
    config.write_text(WAM_TOML)
    out = tmp_path / "table"
    args = [str(root), "--progress", str(progress), "--out", str(out), "--rows", rows, "--wam-config", str(config),
            "--seed", "1000", *extra]  # fmt: skip
    return root, progress, out, args


def test_a_row_trains_evaluates_and_a_rerun_skips_it(
    stage1: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, progress, out, args = table_args(stage1, tmp_path, "prowam", "--episodes", "2")
    assert closed_loop_table.main(args) == 0
    printed = capsys.readouterr().out
    assert "| prowam |" in printed and "16 (4 x 4)" in printed
    row = json.loads((out / "table.json").read_text())[0]
    assert row["episodes"] == 2 and len(row["success_ci95"]) == 2 and row["trainable_parameters"] > 0
    assert [e["seed"] for e in json.loads((out / "prowam" / "closed_loop.json").read_text())["per_episode"]] == [
        1000,
        1001,
    ]
    assert (out / "prowam" / "loss.csv").read_text().splitlines()[0] == "step,loss"
    assert (out / "loss_curves.png").stat().st_size > 0
    stamp = (out / "prowam" / "closed_loop.json").stat().st_mtime_ns
    assert closed_loop_table.main(args) == 0  # finished: nothing is trained or evaluated again
    assert (out / "prowam" / "closed_loop.json").stat().st_mtime_ns == stamp
    assert "training" not in capsys.readouterr().out
    # --report: the finished rows' table from their files, the others named; nothing trained or written
    assert closed_loop_table.main([*args, "--rows", "prowam,joint", "--report"]) == 0
    printed = capsys.readouterr().out
    assert "| prowam |" in printed and printed.rstrip().endswith("not finished: joint")
    assert not (out / "joint").exists() and (out / "prowam" / "closed_loop.json").stat().st_mtime_ns == stamp
    assert closed_loop_table.main([*args[:5], "--rows", "bogus"]) == 2
    # --records keeps the finished rows' results without checkpoints; a table holding them goes on
    records = tmp_path / "records"
    assert closed_loop_table.main([*args, "--report", "--records", str(records)]) == 0
    kept = sorted(f.name for f in (records / "prowam").iterdir())
    assert kept == ["closed_loop.json", "loss.csv", "offline.json", "train_time.json"]
    capsys.readouterr()
    elsewhere = [*args]
    elsewhere[elsewhere.index("--out") + 1] = str(records)
    assert closed_loop_table.main(elsewhere) == 0
    printed = capsys.readouterr().out
    assert "training" not in printed and "| prowam |" in printed and not (records / "prowam" / "run").exists()
    # the image-swap probe reads the same run: one line per pair, then the mean
    import image_swap_probe

    assert image_swap_probe.main([str(out / "prowam" / "run"), str(root), "--frame", "2", "--pairs", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "A with B's image" in lines[0] and lines[-1].startswith("mean shift")


def test_ss_dtpe_rows_train_their_own_stage_1_on_the_same_split(
    stage1: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, progress, out, args = table_args(
        stage1, tmp_path, "sem_only", "--episodes", "1", "--offline-stride", "8", "--env", short_env()
    )
    assert closed_loop_table.main(args) == 0
    printed = capsys.readouterr().out
    assert "| sem_only | ss_dtpe.use_ord=false ss_dtpe.use_temp=false |" in printed
    assert "- sem_only: tab:ss_dtpe_objective_ablation, i)" in printed  # the paper's table and row
    base = json.loads((progress / "config.json").read_text())
    own = json.loads((out / "sem_only" / "progress" / "config.json").read_text())
    assert own["model"]["use_sem"] and not own["model"]["use_ord"] and not own["model"]["use_temp"]
    assert own["val_episodes"] == base["val_episodes"] and own["train_episodes"] == base["train_episodes"]
    switched = ("use_ord", "use_temp")
    assert {k: v for k, v in own["model"].items() if k not in switched} == {
        k: v for k, v in base["model"].items() if k not in switched
    }
    assert {k: v for k, v in own["train"].items() if k != "val_episodes"} == {
        k: v for k, v in base["train"].items() if k != "val_episodes"
    }
    run_cfg = json.loads((out / "sem_only" / "run" / "config.json").read_text())
    assert Path(run_cfg["progress_run"]).resolve() == (out / "sem_only" / "progress").resolve()
    row = json.loads((out / "table.json").read_text())[0]
    assert row["paper"] == closed_loop_table.ABLATION_ROWS["sem_only"].paper
    offline = json.loads((out / "sem_only" / "offline.json").read_text())
    assert offline == row["offline"] and offline["episodes"] == base["val_episodes"]
    assert len(offline["action_l1_by_step"]) == 4 and offline["action_l1"] > 0 and offline["gate_auroc"] is not None


def test_an_ablation_row_changes_its_switch_and_nothing_else() -> None:
    base_model, base_train = closed_loop_table.wam_configs(
        REPO / "configs" / "wam_anchors.toml", closed_loop_table.WAM_ROWS["prowam"], 3000, 32, 0
    )
    for name, spec in closed_loop_table.ABLATION_ROWS.items():
        model, train = closed_loop_table.wam_configs(REPO / "configs" / "wam_anchors.toml", spec, 3000, 32, 0)
        assert train == base_train, name
        changed = {k for k, v in model.to_dict().items() if v != base_model.to_dict()[k]}
        changed_hpim = {k for k, v in model.hpim.to_dict().items() if v != base_model.hpim.to_dict()[k]}
        assert changed - {"hpim"} == set(spec.model) and changed_hpim == set(spec.hpim), name
        if not spec.model and not spec.hpim:
            assert spec.progress and model == base_model, name  # an SS-DTPE row: only its stage 1 differs


def _row(name: str, stage_names: list[str], outcomes: list[list[bool]]) -> dict:
    from prowam_env.rollout import EpisodeOutcome, RolloutResult

    episodes = [EpisodeOutcome(i, "t", all(o), tuple(o), 10, None) for i, o in enumerate(outcomes)]
    result = RolloutResult(episodes, tuple(stage_names)).to_dict()
    return {"row": name, "flags": "", "steps": 4, "batch": 2, "train_wall_s": 60.0, "offline": None, "paper": "p",
            "trainable_parameters": 1000, "env": "e", **result}  # fmt: skip


def test_the_table_has_one_column_per_stage_and_counts_failures_by_stage() -> None:
    names = ["grasp_1", "transport_1", "place_1", "grasp_2", "transport_2", "place_2", "rest"]
    ok, at_grasp_2, at_rest = [True] * 7, [True] * 3 + [False] * 4, [True] * 6 + [False]
    text = closed_loop_table.table([_row("a", names, [ok, at_grasp_2, at_grasp_2, at_rest])])
    head, _, line = text.splitlines()[:3]
    assert "| S_7 |" in head and "S_8" not in head
    cells = [c.strip() for c in line.split("|")]
    assert cells[cells.index("0.25 [0.05, 0.70]") + 1 : cells.index("0.25 [0.05, 0.70]") + 9] == [
        "1.00", "1.00", "1.00", "0.50", "0.50", "0.50", "0.25", "grasp_2 2, rest 1"
    ]  # fmt: skip
    # rows of tasks with different stages (several envs): S_1 / ... / S_K in one column
    other = _row("b", ["grasp", "transport", "place"], [[True, False, False]])
    text = closed_loop_table.table([_row("a", names, [ok]), other])
    assert "S_1 / ... / S_K" in text and "| 1.00 / 0.00 / 0.00 | transport 1 |" in text


def test_rows_expand_ablations_once_each() -> None:
    names = closed_loop_table.expand_rows("prowam,ablations,no_inter,act")
    assert names[0] == "prowam" and names[-1] == "act"
    assert names[1:-1] == list(closed_loop_table.ABLATION_ROWS) and len(set(names)) == len(names)
    assert set(closed_loop_table.ABLATION_ROWS).isdisjoint(closed_loop_table.WAM_ROWS)


def test_a_killed_training_segment_keeps_its_time_up_to_its_last_write(tmp_path: Path) -> None:
    out = tmp_path / "row"
    (out / "run").mkdir(parents=True)

    def killed() -> None:
        (out / "run" / "ckpt").write_text("step 750")
        raise KeyboardInterrupt  # as a session's end stops it

    with pytest.raises(KeyboardInterrupt):
        closed_loop_table._timed(out, killed)
    record = json.loads((out / "train_time.json").read_text())
    assert record["segments"] == [] and "open_since" in record
    ckpt = out / "run" / "ckpt"
    written = record["open_since"] + 120.0  # the checkpoint two minutes into the segment
    os.utime(ckpt, (written, written))
    assert closed_loop_table._timed(out, lambda: 7) == 7
    record = json.loads((out / "train_time.json").read_text())
    assert record["segments"][0] == pytest.approx(120.0, abs=1e-3) and record["estimated"] == [0]
    assert len(record["segments"]) == 2 and record["total_s"] == pytest.approx(sum(record["segments"]))
    assert "open_since" not in record


def test_rows_share_one_autoencoder_fit_which_a_refit_reproduces(
    stage1: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from safetensors.torch import load_file

    root, progress, out, args = table_args(stage1, tmp_path, "prowam,joint", "--episodes", "1", "--env", short_env())
    ae_toml = WAM_TOML.replace('latent = "pooled_pixels"', 'latent = "autoencoder"') + (
        "[model.autoencoder]\nwidth = 4\nlatent_channels = 2\ndownsample = 2\ntoken_patch = 2\nsteps = 3\n"
        "batch_size = 4\n"
    )
    (tmp_path / "wam.toml").write_text(ae_toml.replace("latent_resolution = 8\nlatent_patch = 4\n", ""))
    assert closed_loop_table.main(args) == 0
    assert "[joint] the autoencoder fitted for prowam" in capsys.readouterr().out
    shared = load_file(str(out / "joint" / "run" / "autoencoder" / "model.safetensors"))
    fitted = load_file(str(out / "prowam" / "run" / "autoencoder" / "model.safetensors"))
    alone = tmp_path / "alone"
    assert closed_loop_table.main([*args, "--rows", "joint", "--out", str(alone)]) == 0  # its own fit
    refit = load_file(str(alone / "joint" / "run" / "autoencoder" / "model.safetensors"))
    assert shared.keys() == fitted.keys() == refit.keys()
    assert all((shared[k] == fitted[k]).all() and (refit[k] == fitted[k]).all() for k in fitted)


def test_rows_are_evaluated_in_every_env_given(
    stage1: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    short = short_env()
    _, _, out, args = table_args(
        stage1, tmp_path, "prowam", "--episodes", "1", "--env", "prowam/PickPlace-v0", "--env", short,
        "--env-kwargs", '{"render_mode": "rgb_array"}',
    )  # fmt: skip
    assert closed_loop_table.main(args) == 0
    printed = capsys.readouterr().out
    assert "| row | env | flags |" in printed
    assert "| prowam | prowam/PickPlace-v0 |" in printed and f"| prowam | {short} |" in printed
    rows = json.loads((out / "table.json").read_text())
    assert [r["env"] for r in rows] == ["prowam/PickPlace-v0", short]
    assert all(r["env_kwargs"] == {"render_mode": "rgb_array"} for r in rows)
    assert rows[1]["mean_steps"] == 3 and rows[0]["mean_steps"] > 3  # each env's own rollouts
    assert (out / "prowam" / "closed_loop.json").is_file()
    assert (out / "prowam" / "closed_loop_prowam_test_PickPlace3-v0.json").is_file()
    assert printed.count("- prowam: the full model") == 1


def test_every_rows_stage_2_trains_with_the_recipes_options(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    """A row's WAM switches on top of anchors, end-effector chunks and the anchor frame (the recipe):
    a training step and a policy tick, so no row of a long table dies hours in (HPIM-only once did)."""
    import dataclasses

    from wam_helpers import TINY_W, sample_camera

    from prowam_env import PickPlaceEnv
    from prowam_model.wam.policy import ProWAMPolicy
    from prowam_model.wam.train import WAMTrainConfig, train_wam

    root, progress = stage1
    recipe = dataclasses.replace(
        TINY_W, anchors=2, anchor_width=8, camera=sample_camera(), action_space="ee", anchor_frame=True
    )
    env = PickPlaceEnv()
    obs, info = env.reset(seed=1000)
    # the rows that wire the model differently (variant, progress source or routing, modulation path);
    # the other HPIM switches change values inside the same modules, which tests/prowam_model covers
    wiring = {
        k: v for k, v in closed_loop_table.ALL_WAM_ROWS.items() if v.variant != "prowam" or v.model or "path" in v.hpim
    }
    assert {"joint", "hpim_only", "time_only", "path_all_future", "path_action_visual", "hpim_context"} <= set(wiring)
    for name, spec in {"prowam": closed_loop_table.WAM_ROWS["prowam"], **wiring}.items():
        hpim = dataclasses.replace(recipe.hpim, **spec.hpim)
        cfg = dataclasses.replace(recipe, variant=spec.variant, hpim=hpim, **spec.model)
        run = tmp_path / name
        train_wam(root, run, progress, cfg, WAMTrainConfig(steps=1, batch_size=2, warmup_steps=0, log_every=1))
        chunk = ProWAMPolicy.from_run(run, seed=0).act(obs, info["task"])
        assert chunk.shape[1] == 8 and np.isfinite(chunk).all(), name
    env.close()


def test_a_gripper_hold_has_its_own_closed_loop_files_for_the_prowam_rows_only(tmp_path: Path) -> None:
    from argparse import Namespace

    assert closed_loop_table.closed_loop_file(tmp_path, "prowam/PickPlace-v0", 20).name == "closed_loop_hold20.json"
    assert (
        closed_loop_table.closed_loop_file(tmp_path, "prowam/RoundTrip-v0", 20).name
        == "closed_loop_prowam_RoundTrip-v0_hold20.json"
    )
    assert closed_loop_table.closed_loop_file(tmp_path, "prowam/RoundTrip-v0").name == (
        "closed_loop_prowam_RoundTrip-v0.json"
    )
    args = Namespace(gripper_min_hold=20)
    assert closed_loop_table.row_hold(args, "joint") == 20 and closed_loop_table.row_hold(args, "act") == 0
    row = tmp_path / "joint"
    row.mkdir()
    (row / "offline.json").write_text("{}")
    (row / "closed_loop_prowam_RoundTrip-v0.json").write_text("{}")
    assert closed_loop_table.recorded(row, "joint", ["prowam/RoundTrip-v0"])
    assert not closed_loop_table.recorded(row, "joint", ["prowam/RoundTrip-v0"], 20)  # rolled out again with it
