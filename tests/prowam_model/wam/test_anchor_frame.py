"""The anchor frame: end-effector chunks relative to the current phase's anchor (wam.anchor_frame)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from wam_helpers import TINY_W, random_batch, sample_camera, seeded_wam

from prowam_cli.main import main
from prowam_env import PickPlaceEnv
from prowam_model.wam.anchors import backproject, gripper_phases, phase_at, phase_threshold
from prowam_model.wam.eval import evaluate_wam
from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.policy import ProWAMPolicy
from prowam_model.wam.train import WAMTrainConfig, train_wam


def test_the_phase_counts_the_crossings_before_each_frame() -> None:
    command = np.array([0.08, 0.08, 0.0, 0.0, 0.0, 0.08, 0.08])  # close at frame 2, open at frame 5
    assert gripper_phases(command, 0.04).tolist() == [0, 0, 0, 1, 1, 1, 2]  # a_2 executed: phase 1 from t = 3
    assert gripper_phases(command, 0.04, delay=2).tolist() == [0, 0, 0, 0, 0, 1, 1]  # the frame moves 2 later
    assert [phase_at([2, 5], t, 2) for t in range(7)] == [0, 0, 0, 0, 0, 1, 1]
    assert gripper_phases(np.zeros(4), 0.04).tolist() == [0, 0, 0, 0]
    assert phase_threshold(np.r_[np.zeros(50), np.full(50, 0.08)]) == pytest.approx(0.04)


def test_a_constant_gripper_command_has_no_phases() -> None:
    with pytest.raises(ValueError, match="gripper command is constant"):
        phase_threshold(np.full(10, 0.08))


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"anchors": 0, "action_space": "ee"}, "anchors = 0"),
        ({"anchors": 2}, "action_space = 'joint'"),
        ({"anchors": 2, "action_space": "ee", "anchor_switch_delay": -1}, "anchor_switch_delay must be >= 0"),
    ],
)
def test_the_anchor_frame_needs_anchors_and_ee_chunks(fields: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        WAMConfig(anchor_frame=True, camera=sample_camera(), **fields)  # type: ignore[arg-type]


def framed_wam() -> JointWAM:
    cfg = WAMConfig(
        dim=32, heads=2, layers=3, action_horizon=6, future_frames=2, frame_stride=2, image_size=(32, 32),
        latent="pooled_pixels", latent_resolution=8, latent_patch=4, anchors=2, anchor_width=8,
        camera=sample_camera(), action_space="ee", anchor_frame=True,
    )  # fmt: skip
    wam = seeded_wam(cfg)
    wam.anchor_height.copy_(torch.tensor([0.02, 0.05]))
    wam.frame_mean.copy_(torch.tensor([[0.45, 0.0, 0.17], [0.44, 0.01, 0.2]]))
    wam.frame_std.copy_(torch.tensor([[0.09, 0.15, 0.13], [0.08, 0.14, 0.12]]))
    return wam.eval()


def test_the_reference_is_the_phase_anchor_on_its_plane() -> None:
    wam, cam = framed_wam(), sample_camera()
    p = np.array([[0.5, 0.1, 0.02], [0.4, -0.2, 0.05]])  # the grasp and the release, each at its plane's height
    uv = torch.from_numpy(cam.project(p)[0])[None].expand(3, -1, -1)  # (3, K, 2)
    ref = wam.reference(uv, torch.tensor([0, 1, 7]))  # past the last anchor: the last one
    torch.testing.assert_close(ref, torch.from_numpy(p[[0, 1, 1]]).float(), atol=1e-5, rtol=0)
    torch.testing.assert_close(backproject(uv, cam, wam.anchor_height)[0], torch.from_numpy(p).float(), atol=1e-5,
                               rtol=0)  # fmt: skip


def test_sampled_positions_move_with_the_anchor() -> None:
    wam = framed_wam()
    with torch.no_grad():  # the tokens ignore the anchors: only the frame's origin differs between the two draws
        for layer in (wam.anchor_in, wam.frame_in):
            layer.weight.zero_()  # type: ignore[union-attr]
            layer.bias.zero_()  # type: ignore[union-attr]
    batch = random_batch()
    batch.anchor_phase = torch.tensor([0, 1, 0])
    batch.actions = torch.zeros(3, 6, 10)  # ten ee dims: position, two rotation columns, gripper
    wam.action_head[1] = torch.nn.Linear(32, 10)
    wam.action_in = torch.nn.Linear(10, 32)
    wam.action_dim = 10
    uv1 = torch.tensor([[[0.1, 0.2], [-0.3, 0.1]]]).expand(3, -1, -1)
    uv2 = uv1 + torch.tensor([0.05, -0.1])
    a1, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0), anchor_uv=uv1)
    a2, _, _ = wam.sample(batch, generator=torch.Generator().manual_seed(0), anchor_uv=uv2)
    shift = (wam.reference(uv2, batch.anchor_phase) - wam.reference(uv1, batch.anchor_phase)) / wam.frame_std[0]
    torch.testing.assert_close(a2[..., :3] - a1[..., :3], shift[:, None].expand(-1, 6, -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(a2[..., 3:], a1[..., 3:])  # rotation and gripper are not shifted


def test_training_learns_offsets_from_the_recorded_anchor() -> None:
    wam = framed_wam()
    batch = random_batch()
    batch.anchor_uv = torch.rand(3, 2, 2) * 2 - 1
    batch.anchor_valid = torch.ones(3, 2, dtype=torch.bool)
    batch.anchor_phase = torch.tensor([0, 1, 1])
    with pytest.raises(ValueError, match="needs anchor_uv and anchor_phase"):
        wam(dataclasses.replace(batch, anchor_phase=None))
    wam.action_head[1] = torch.nn.Linear(32, 10)
    wam.action_in = torch.nn.Linear(10, 32)
    batch.actions = torch.randn(3, 6, 10)
    out = wam(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out.loss) and out.parts["act"] > 0


@pytest.fixture(scope="module")
def anchor_frame_run(stage1: tuple[Path, Path]) -> Path:
    root, progress = stage1
    run = root.parent / "wam_anchor_frame"
    cfg = dataclasses.replace(TINY_W, anchors=2, anchor_width=8, camera=sample_camera(), action_space="ee",
                              anchor_frame=True, anchor_switch_delay=3)  # fmt: skip
    train_wam(root, run, progress, cfg, WAMTrainConfig(steps=4, batch_size=4, warmup_steps=0, log_every=1))
    return run


def test_a_run_in_the_anchor_frame_counts_phases_as_training_does(
    stage1: tuple[Path, Path], anchor_frame_run: Path
) -> None:
    root, run = stage1[0], anchor_frame_run
    assert json.loads((run / "config.json").read_text())["model"]["anchor_frame"] is True
    assert "anchors" in evaluate_wam(run, root, stride=8)  # held-out frames get their phases too
    for latch in (False, True):
        policy = ProWAMPolicy.from_run(run, anchor_latch=latch)
        assert policy.model.wam.frame_std.min() > 0 and policy._gripper_threshold is not None
        env = PickPlaceEnv()
        obs, info = env.reset(seed=1000)
        phases, commands, anchors = [], [], []
        for _ in range(24):
            phases.append(policy.phase)  # the phase this tick's chunk (if one is sampled) starts in
            a = policy.act(obs, info["task"])[0]
            anchors.append(policy._anchor_uv)
            commands.append(a[policy.ee.other_cols[0]])  # type: ignore[union-attr]
            obs, _, term, trunc, info = env.step(a)
            assert not (term or trunc)
        env.close()
        assert phases == gripper_phases(np.array(commands), policy._gripper_threshold, 3).tolist()
        if latch:  # the first frame's anchors, kept
            assert all(u is anchors[0] for u in anchors) and anchors[0] is not None
        else:
            assert all(u is None for u in anchors)
    out = root.parent / "wam_anchor_frame_relocate"
    assert main(["eval", str(run), "--env", "prowam/PickPlace-v0", "--episodes", "1", "--relocate-anchors",
                 "--out", str(out)]) == 0  # fmt: skip
    assert json.loads((out / "closed_loop.json").read_text())["anchor_latch"] is False


@pytest.mark.parametrize("hold", [0, 5])
def test_the_gripper_hold_keeps_a_flickering_command_on_the_side_it_crossed_to(
    anchor_frame_run: Path, hold: int
) -> None:
    """Chunks whose gripper command alternates every tick: without a hold every tick is a crossing (and a
    phase), with one the executed command stays on the side it crossed to for ``hold`` ticks."""
    policy = ProWAMPolicy.from_run(anchor_frame_run, gripper_min_hold=hold)
    col, thr = policy.ee.other_cols[0], policy._gripper_threshold  # type: ignore[union-attr]
    assert thr is not None
    lo, hi = float(np.float32(thr - 0.02)), float(np.float32(thr + 0.02))  # exact in the float32 chunk
    n = policy.n_action_steps

    def flicker(batch: object, skip: int, state: object = None, prefix: object = None) -> tuple:
        chunk = np.zeros((n, len(policy.ee.action_names)), dtype=np.float32)  # type: ignore[union-attr]
        chunk[:, :7] = np.asarray(state)[:7]  # the arm stays where it is
        chunk[:, col] = [lo if (policy._t + i) % 2 == 0 else hi for i in range(n)]  # open, close, open, ...
        return chunk, 0.0, torch.zeros(n, 1)

    policy._plan = flicker  # type: ignore[method-assign]
    env = PickPlaceEnv()
    obs, info = env.reset(seed=1000)
    executed = [float(policy.act(obs, info["task"])[0][col]) for _ in range(3 * n)]
    env.close()
    above = [c > thr for c in executed]
    crossings = [t for t in range(1, len(above)) if above[t] != above[t - 1]]
    assert crossings == policy._crossings
    if hold == 0:
        assert executed == [lo if t % 2 == 0 else hi for t in range(3 * n)]  # as sampled
    else:
        assert crossings == list(range(1, 3 * n, hold))  # a new side at most every `hold` ticks
        assert set(executed) == {lo, hi}  # held with the last command of its side, nothing invented
    with pytest.raises(ValueError, match="gripper_min_hold must be >= 0"):
        ProWAMPolicy.from_run(anchor_frame_run, gripper_min_hold=-1)


def test_the_gripper_hold_needs_the_anchor_frame(stage2: Path) -> None:
    with pytest.raises(ValueError, match="gripper_min_hold needs a run with end-effector chunks"):
        ProWAMPolicy.from_run(stage2, gripper_min_hold=3)


def test_an_action_prefix_is_given_and_returned_in_absolute_units_with_the_anchor_frame() -> None:
    """The chunk is sampled relative to the phase's anchor; a fixed prefix is absolute, whatever the anchor."""
    wam = framed_wam()
    batch = random_batch()
    batch.anchor_phase = torch.tensor([0, 1, 0])
    prefix = torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(1))  # (B, L, A) normalised absolute
    uv1 = torch.tensor([[[0.1, 0.2], [-0.3, 0.1]]]).expand(3, -1, -1)
    for uv in (uv1, uv1 + torch.tensor([0.05, -0.1])):
        g = torch.Generator().manual_seed(0)
        actions, _, _ = wam.sample(batch, generator=g, anchor_uv=uv, action_prefix=prefix)
        torch.testing.assert_close(actions[:, :2], prefix, rtol=0, atol=1e-6)


def test_the_papers_analyses_run_on_a_run_with_the_recipes_options(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    """Anchors, end-effector chunks and the anchor frame (the quickstart's recipe): the analyses read the
    held-out episodes as the trainer did (its action space, anchor targets and phases)."""
    root, progress = stage1
    run = root.parent / "wam_recipe_analyses"
    cfg = dataclasses.replace(TINY_W, anchors=2, anchor_width=8, camera=sample_camera(), action_space="ee",
                              anchor_frame=True)  # fmt: skip
    train_wam(root, run, progress, cfg, WAMTrainConfig(steps=2, batch_size=4, warmup_steps=0, log_every=1))
    out = tmp_path / "att"
    assert main(["eval", str(run), "--analysis", "attention", "--out", str(out)]) == 0
    maps = json.loads((out / "analysis.json").read_text())["maps"]
    assert maps and all(Path(r["png"]).stat().st_size > 0 for r in maps.values())
    out = tmp_path / "fp"
    assert main(["eval", str(run), "--analysis", "future-perturbation", "--out", str(out), "--stride", "8"]) == 0
    offline = json.loads((out / "analysis.json").read_text())["offline"]
    assert set(offline) == {"none", "near", "long"} and offline["none"]["l1"] > 0
