"""The ``prowam`` LeRobot policy plugin: lerobot-train discovers and trains it, prowam eval and LeRobot's loader
open its checkpoint, its batches and loss equal ``prowam train --stage wam``'s, the Fast-WAM backbone trains
and acts through it."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_helpers import lerobot_eval
from torch.utils.data import default_collate
from wam_helpers import TINY_W

from prowam_cli.main import main
from prowam_model.wam.hpim import HPIMConfig
from prowam_model.wam.joint_wam import WAMConfig

pytestmark = pytest.mark.filterwarnings("ignore:CUDA is not available:UserWarning")

REPO = Path(__file__).resolve().parents[2]
TASK = "pick up the red cube and place it on the blue plate"


def _changed(prefix: str, value: dict, default: dict) -> list[str]:
    """draccus arguments for the fields of ``value`` that differ from ``default`` (nested tables recursed)."""
    out = []
    for k, v in value.items():
        if isinstance(v, dict):
            out += _changed(f"{prefix}.{k}", v, default[k])
        elif v != default[k]:
            out.append(f"--{prefix}.{k}={v}")
    return out


TINY_W_ARGS = _changed("policy.wam", TINY_W.to_dict(), WAMConfig().to_dict())  # TINY_W on the command line


@pytest.fixture(scope="module")
def lerobot_run(stage1: tuple[Path, Path]) -> Path:
    """``lerobot-train --policy.type=prowam`` for 2 steps: LeRobot finds the installed plugin with no flag."""
    root, progress = stage1
    out = root.parent / "lerobot_run"
    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--policy.type=prowam",
        f"--policy.progress_checkpoint={progress}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        *TINY_W_ARGS,
        "--dataset.repo_id=local/dataset",
        f"--dataset.root={root}",
        "--steps=2",
        "--batch_size=2",
        "--save_freq=2",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def _open_policy(path: Path):  # -> (policy, preprocessor, postprocessor), as lerobot-eval opens them
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_prowam import ProWAMPolicy  # importing the package registers the "prowam" config

    cfg = PreTrainedConfig.from_pretrained(path)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    return ProWAMPolicy.from_pretrained(path), pre, post


def _training_dataset(cfg, root: Path):  # -> (LeRobotDataset, metadata), as lerobot-train opens them
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/dataset", root=root)
    delta = resolve_delta_timestamps(cfg, meta)
    return LeRobotDataset("local/dataset", root=root, delta_timestamps=delta, video_backend="pyav"), meta


def test_lerobot_train_saves_a_checkpoint_that_prowam_eval_and_lerobot_open(
    stage1: tuple[Path, Path], lerobot_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, progress = stage1
    folder = lerobot_run / "checkpoints" / "000002" / "pretrained_model"
    for name in ("model.safetensors", "config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (folder / name).is_file(), name
    saved = json.loads((folder / "config.json").read_text())
    assert saved["type"] == "prowam" and saved["backbone"] == "small"
    assert saved["progress_config"]["stage"] == "progress" and saved["dataset_root"] == str(root.resolve())
    info = json.loads((root / "meta" / "info.json").read_text())
    mean_length = info["total_frames"] / info["total_episodes"]
    assert saved["wam"] == {**TINY_W.to_dict(), "image_size": [32, 32], "mean_episode_length": mean_length}

    # prowam eval opens the pretrained_model folder (and the output folder) as a stage-2 run
    out = tmp_path / "eval"
    assert main(["eval", str(folder), str(root), "--out", str(out), "--stride", "8"]) == 0
    assert "action chunk" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    stage1_split = json.loads((progress / "config.json").read_text())["val_episodes"]
    assert m["episodes"] == stage1_split and Path(m["checkpoint"]) == folder.resolve()
    assert len(m["action"]["l1_by_step"]) == TINY_W.action_horizon and np.isfinite(m["action"]["l1"])
    assert m["gate"]["frames"] > 0

    from safetensors.torch import load_file

    from prowam_model.wam.runs import load_wam_run

    config, model, ckpt = load_wam_run(lerobot_run)  # the training output folder: its checkpoints/last
    assert ckpt == folder.resolve() and config["val_episodes"] == stage1_split
    weights = load_file(folder / "model.safetensors")
    for k, v in model.state_dict().items():
        assert torch.equal(v, weights[f"model.{k}"]), k
    p1 = load_file(progress / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    for k, v in p1.items():
        assert torch.equal(weights[f"model.progress.{k}"], v), k  # the frozen SS-DTPE, bit-identical

    # LeRobot's loader: from_pretrained, processors, select_action once per tick
    policy, pre, post = _open_policy(folder)
    assert type(policy).__module__ == "lerobot_policy_prowam.modeling_prowam"
    obs = {"observation.images.front": torch.rand(3, 128, 128), "observation.state": torch.zeros(9), "task": TASK}
    policy.reset()
    calls, states, actions = [], [], []
    sample = policy.model.wam.sample
    policy.model.wam.sample = lambda *a, **k: calls.append(1) or sample(*a, **k)  # type: ignore[method-assign]
    for _ in range(3):
        actions.append(post(policy.select_action(pre(dict(obs)))))
        states.append(policy._state.z.clone())
    assert policy.config.n_action_steps == 2 and len(calls) == 2  # ticks 0 and 2
    assert all(a.shape == (1, 8) and torch.isfinite(a).all() for a in actions)
    assert not torch.equal(states[0], states[1])  # SS-DTPE advanced on a tick without sampling
    policy.reset()
    assert torch.allclose(post(policy.select_action(pre(dict(obs)))), actions[0])  # reset: same memory and noise


def test_lerobot_eval_runs_the_prowam_checkpoint_on_the_prowam_env(lerobot_run: Path, tmp_path: Path) -> None:
    """``lerobot-eval --policy.path=... --env.type=prowam_pickplace``, neither plugin named by a flag."""
    info = lerobot_eval(lerobot_run / "checkpoints" / "last" / "pretrained_model", tmp_path / "eval")
    overall = info["overall"]
    assert overall["n_episodes"] == 1 and np.isfinite(overall["avg_sum_reward"])


def test_plugin_batch_and_loss_equal_the_stage2_trainers(stage1: tuple[Path, Path]) -> None:
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_policy_prowam import ProWAMConfig
    from prowam_data.constants import GATE_TARGET, GATE_VALID
    from prowam_model.wam.data import collate, prepare

    root, progress = stage1
    cfg = ProWAMConfig(progress_checkpoint=str(progress), wam=TINY_W, device="cpu")
    ds, meta = _training_dataset(cfg, root)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ends = np.cumsum([int(n) for n in meta.episodes["length"]])
    picks = [int(ends[0]) - 1, int(ends[0]), 5, int(ends[2]) - 3]  # episode ends (padded futures/chunks), starts
    raw = default_collate([ds[i] for i in picks])
    wb = policy.training_batch(pre(dict(raw)))  # the preprocessor drops frame_index and the gate labels

    data, text = prepare(root, {**cfg.progress_config, "image_key": cfg.image_key}, policy.model.progress)
    pos = {e.base.episode_index: i for i, e in enumerate(data.episodes)}
    rows = [(pos[int(e)], int(t)) for e, t in zip(raw["episode_index"], raw["frame_index"], strict=True)]
    ref = collate(data.episodes, rows, cfg.wam, text, policy.model.progress, cfg.wam.mean_episode_length)
    assert not ref.future_valid.all() and not ref.action_valid.all()  # the picks do cross episode ends
    for name in ("image", "future_images", "future_valid", "action_valid", "text", "text_mask", "z", "z_prev",
                 "prev_action", "t_norm", "gate_target", "gate_valid"):  # fmt: skip
        assert torch.equal(getattr(wb, name), getattr(ref, name)), name
    for name in ("state", "actions"):  # LeRobot divides by std + 1e-8, prowam by max(std, 1e-6)
        torch.testing.assert_close(getattr(wb, name), getattr(ref, name), rtol=1e-5, atol=1e-5, msg=name)
    with_labels = policy.training_batch({**pre(dict(raw)), GATE_TARGET: raw[GATE_TARGET], GATE_VALID: raw[GATE_VALID]})
    assert torch.equal(with_labels.gate_target, ref.gate_target) and torch.equal(with_labels.gate_valid, ref.gate_valid)

    policy.train()
    ours = policy.model.wam(wb, generator=torch.Generator().manual_seed(0))
    theirs = policy.model.wam(ref, generator=torch.Generator().manual_seed(0))
    assert set(ours.parts) == {"act", "vid", "gate"}
    torch.testing.assert_close(ours.loss, theirs.loss, rtol=1e-5, atol=1e-6)


def test_fastwam_backbone_trains_and_acts_through_the_plugin(stage1: tuple[Path, Path], tmp_path: Path) -> None:
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_policy_prowam import ProWAMConfig
    from prowam_model.wam.fastwam import FastJointWAM
    from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig
    from prowam_model.wam.runs import load_wam_run

    root, progress = stage1
    wam = WAMConfig(dim=16, heads=2, layers=3, action_horizon=4, future_frames=1, frame_stride=4,
                    image_size=(32, 32), latent="pooled_pixels", latent_resolution=8, latent_patch=4,
                    hpim=HPIMConfig(dim=8, heads=2))  # fmt: skip
    fastwam = FastWAMBackboneConfig.tiny(num_layers=3, num_inference_steps=2)
    cfg = ProWAMConfig(progress_checkpoint=str(progress), wam=wam, backbone="fastwam", fastwam=fastwam, device="cpu")
    assert cfg.observation_delta_indices == [0, 1, 2, 3, 4]  # 1 + 4 N_f pixel frames at frame_stride / 4
    ds, meta = _training_dataset(cfg, root)
    policy = make_policy(cfg, ds_meta=meta)
    assert isinstance(policy.model.wam, FastJointWAM)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    batch = pre(dict(default_collate([ds[i] for i in (0, 50, 106)])))

    policy.train()
    torch.manual_seed(0)
    loss, info = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and set(info) == {"act", "vid", "gate", "gate_mean"}
    assert loss.item() == pytest.approx(info["act"] + info["vid"] + 0.05 * info["gate"], rel=1e-5)
    hpim = policy.model.wam.hpim
    for name, module in (("relevance", hpim.relevance[1]), ("gate", hpim.gate_net)):  # the bias is in the graph
        assert sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None) > 0, name
    assert all(p.grad is None for p in policy.model.progress.parameters())  # SS-DTPE frozen

    obs = {"observation.images.front": torch.rand(3, 128, 128), "observation.state": torch.zeros(9), "task": TASK}
    policy.reset()
    action = post(policy.select_action(pre(dict(obs))))
    assert action.shape == (1, 8) and torch.isfinite(action).all()

    policy.save_pretrained(tmp_path)  # a LeRobot checkpoint folder, as lerobot-train writes it
    pre.save_pretrained(tmp_path)
    config, model, _ = load_wam_run(tmp_path)
    assert config["backbone"] == "fastwam" and isinstance(model.wam, FastJointWAM)
    torch.testing.assert_close(model.state_dict(), policy.model.state_dict())


def test_config_errors_name_the_field(stage1: tuple[Path, Path]) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_policy_prowam import ProWAMConfig

    root, _ = stage1
    with pytest.raises(ValueError, match=r"wam.frame_stride \(2\) must be a multiple of 4"):
        ProWAMConfig(wam=TINY_W, backbone="fastwam", device="cpu")
    with pytest.raises(ValueError, match="backbone must be one of"):
        ProWAMConfig(backbone="large", device="cpu")
    for wam in (dataclasses.replace(TINY_W, action_space="ee"), dataclasses.replace(TINY_W, anchors=2)):
        with pytest.raises(ValueError, match="trained by `prowam train` and rolled out by `prowam eval --env` only"):
            ProWAMConfig(wam=wam, device="cpu")
    with pytest.raises(ValueError, match="progress_checkpoint is required"):
        make_policy(ProWAMConfig(wam=TINY_W, device="cpu"), ds_meta=LeRobotDatasetMetadata("local/dataset", root=root))
