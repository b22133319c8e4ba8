"""A ``lerobot-train --policy.type=prowam`` checkpoint as a stage-2 run: what ``prowam eval`` and
``prowam_model.policy.ProWAMPolicy`` read (``prowam_model.train_wam.load_wam_run`` calls this).

Accepted paths: the ``pretrained_model`` folder lerobot-train writes, the checkpoint folder above it
(``checkpoints/000002``), or the training output folder (its ``checkpoints/last``). The model is the
policy's ``ProWAM`` built by LeRobot's own class (strict weight loading); the state and action
normalisation come from the saved preprocessor's statistics, the held-out episodes from the stage-1
split of the frozen SS-DTPE.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features
from safetensors.torch import load_file

from lerobot_policy_prowam.configuration_prowam import ProWAMConfig
from lerobot_policy_prowam.modeling_prowam import ProWAMPolicy, loading_checkpoint
from lerobot_policy_prowam.processor_prowam import make_prowam_pre_post_processors
from prowam_data.constants import ACTION, OBS_STATE
from prowam_model.checkpoint import CheckpointError, lerobot_prowam_folder, load_weights
from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig
from prowam_model.wam.joint_wam import WAMConfig
from prowam_model.wam.model import load_wam_checkpoint


def _normaliser(folder: Path) -> dict[str, dict[str, list[float]]]:
    """mean/std (std + the normaliser's eps, so that x -> (x - mean) / std is LeRobot's) of state and action."""
    pipeline = folder / "policy_preprocessor.json"
    try:
        steps = json.loads(pipeline.read_text())["steps"]
    except (OSError, json.JSONDecodeError, KeyError) as err:
        raise CheckpointError(f"{pipeline}: unreadable preprocessor ({err})") from err
    step = next((s for s in steps if s.get("registry_name") == "normalizer_processor"), None)
    if step is None or "state_file" not in step:
        raise CheckpointError(f"{pipeline}: no normalizer_processor step with statistics")
    stats = load_file(folder / step["state_file"])
    eps = float(step.get("config", {}).get("eps", 1e-8))
    out = {}
    for key in (OBS_STATE, ACTION):
        if f"{key}.mean" not in stats:
            raise CheckpointError(f"{folder / step['state_file']}: no {key} statistics")
        out[key] = {"mean": stats[f"{key}.mean"].tolist(), "std": (stats[f"{key}.std"] + eps).tolist()}
    return out


def load_lerobot_prowam(folder: Path) -> tuple[dict[str, Any], Any, Path]:
    """(stage-2 config dict, ProWAM in eval mode, folder) of a LeRobot prowam ``pretrained_model`` folder."""
    folder = Path(folder)
    try:
        cfg = PreTrainedConfig.from_pretrained(folder)
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{folder}: unreadable prowam policy config ({err})") from err
    with loading_checkpoint():
        policy = ProWAMPolicy(cfg)
    load_weights(policy, folder)  # strict: names and shapes
    norms = _normaliser(folder)
    p_config = dict(cfg.progress_config)
    config = {
        "stage": "wam",
        "format": "lerobot",
        "dataset": cfg.dataset_root,
        "backbone": cfg.backbone,
        "model": cfg.wam.to_dict(),
        "fastwam": cfg.fastwam.to_dict(),
        "action_dim": int(cfg.action_feature.shape[0]),
        "state_dim": int(cfg.robot_state_feature.shape[0]) if cfg.robot_state_feature else 1,
        "text_dim": policy.model.progress.encoder.cfg.text_dim,
        "image_key": cfg.image_key,
        "progress_checkpoint": cfg.progress_checkpoint,
        "progress_config": {**p_config, "image_key": cfg.image_key},  # prepare() reads O_t from this camera
        "state_norm": norms[OBS_STATE],
        "action_norm": norms[ACTION],
        "train_episodes": p_config.get("train_episodes", []),
        "val_episodes": p_config.get("val_episodes", []),  # the stage-1 split (SS-DTPE never saw them)
    }
    return config, policy.model.eval(), folder


def export_prowam_run(run: Path, out: Path, checkpoint: Path | None = None) -> Path:
    """A ``prowam train --stage wam`` run as a LeRobot prowam ``pretrained_model`` folder in ``out``.

    What ``lerobot-eval --policy.path=OUT`` and ``ProWAMPolicy.from_pretrained`` read: ``config.json``
    (``--policy.type=prowam`` with the run's WAM config, the frozen SS-DTPE's config and checkpoint,
    and the features LeRobot's ``make_policy`` derives from the run's dataset), ``model.safetensors``
    (the frozen SS-DTPE and the WAM, the run's weights unchanged) and the pre/post-processors with
    the dataset's ``meta/stats.json`` statistics, which ``prowam train --stage wam`` normalised with.
    """
    folder = lerobot_prowam_folder(Path(checkpoint) if checkpoint else Path(run))
    if folder is not None:
        raise CheckpointError(f"{run}: already a LeRobot prowam checkpoint ({folder})")
    config, model, ckpt = load_wam_checkpoint(Path(run), checkpoint)
    dataset = Path(config["dataset"])
    try:
        meta = LeRobotDatasetMetadata("local/prowam_export", root=dataset)
    except Exception as err:  # noqa: BLE001 - LeRobot raises several types for a missing or bad dataset
        raise CheckpointError(f"{run}: its dataset {dataset} is not readable ({err})") from err
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    cfg = ProWAMConfig(
        device="cpu",
        push_to_hub=False,
        input_features={k: f for k, f in features.items() if k not in outputs},
        output_features=outputs,
        progress_checkpoint=str(config["progress_checkpoint"]),
        progress_config=dict(config["progress_config"]),  # the stage-1 config, with its split
        image_key=config["image_key"],
        dataset_root=str(dataset.resolve()),
        backbone=config.get("backbone", "small"),
        wam=WAMConfig.from_dict(config["model"]),
        fastwam=FastWAMBackboneConfig.from_dict(config["fastwam"]) if "fastwam" in config else FastWAMBackboneConfig(),
    )
    with loading_checkpoint():  # the SS-DTPE is built from its config; its weights are the run's
        policy = ProWAMPolicy(cfg)
    policy.model.load_state_dict(model.state_dict(), strict=True)
    out = Path(out)
    policy.save_pretrained(out)
    preprocessor, postprocessor = make_prowam_pre_post_processors(cfg, meta.stats)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    return out.resolve()
