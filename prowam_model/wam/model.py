"""The stage-2 model: the frozen SS-DTPE and the joint WAM with HPIM, one builder, one loader.

``build_wam`` is the only place a WAM is built (``prowam train``, a run's ``config.json`` through
``build_prowam``, and the LeRobot plugin's policy); ``load_wam_checkpoint`` opens a ``prowam
train --stage wam`` run with its weights. (``prowam_model.wam.runs.load_wam_run`` also opens a
``lerobot-train`` output.)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from torch import nn

from prowam_model.checkpoint import load_weights, open_checkpoint
from prowam_model.progress.model import ProgressModel, build_progress_model
from prowam_model.wam.flow import RectifiedFlow
from prowam_model.wam.joint_wam import JointWAM, WAMConfig

if TYPE_CHECKING:
    from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig

BACKBONES = ("small", "fastwam")


class ProWAM(nn.Module):
    """The frozen SS-DTPE (``progress``) and the joint WAM with HPIM (``wam``), saved together.

    ::

        O_t, a_{t-1}, instruction --> progress (SS-DTPE, frozen) --> Z_t ----------+
                                                                                   |
        O_t, O_{t+k}, text, state --> wam: MoT [context | future video | actions]  |
                                        action -> future logits + log(beta) <-- HPIM(Z_t)
                                        --> flow velocity of the action chunk and of the future latents
    """

    def __init__(self, progress: ProgressModel, wam: nn.Module) -> None:
        super().__init__()
        self.progress = progress
        self.wam = wam
        self.freeze_progress()

    def freeze_progress(self) -> None:
        self.progress.eval()
        for p in self.progress.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True) -> ProWAM:
        super().train(mode)
        self.progress.eval()  # frozen: never in training mode
        return self


def build_wam(
    cfg: WAMConfig,
    progress: ProgressModel,
    action_dim: int,
    state_dim: int,
    fastwam: FastWAMBackboneConfig | None = None,
) -> ProWAM:
    """``ProWAM(progress, wam)``: the small backbone (``JointWAM``), or LeRobot's Fast-WAM with ``fastwam``."""
    pc = progress.encoder.cfg
    kwargs = dict(
        action_dim=action_dim,
        state_dim=state_dim,
        text_dim=pc.text_dim,
        progress_dim=pc.hidden,
        progress_tokens=pc.progress_tokens,
        prev_action_dim=progress.encoder.action_dim,  # a_{t-1} as SS-DTPE reads it: the dataset's action
    )
    if fastwam is None:
        return ProWAM(progress, JointWAM(cfg, **kwargs))
    # lazy: the Fast-WAM backbone imports LeRobot's Wan modules (about 5 s), needed only for this backbone
    from prowam_model.wam.fastwam import FastJointWAM

    return ProWAM(progress, FastJointWAM(cfg, fastwam, **kwargs))


def set_euler_steps(wam: nn.Module, steps: int) -> None:
    """Sample with ``steps`` Euler steps instead of the config's (``flow.infer_steps``; Fast-WAM's own)."""
    if steps < 1:
        raise ValueError(f"euler_steps must be >= 1, got {steps}")
    if isinstance(wam, JointWAM):
        wam.flow = RectifiedFlow(dataclasses.replace(wam.cfg.flow, infer_steps=int(steps)))
    else:  # FastJointWAM: LeRobot's sampler reads its backbone config
        wam.fcfg = dataclasses.replace(wam.fcfg, num_inference_steps=int(steps))


def build_prowam(config: dict[str, Any]) -> ProWAM:
    """The model a stage-2 ``config.json`` describes (weights not loaded)."""
    fastwam = None
    if config.get("backbone", "small") == "fastwam":
        from prowam_model.wam.fastwam_backbone import FastWAMBackboneConfig  # lazy: as in build_wam

        fastwam = FastWAMBackboneConfig.from_dict(config["fastwam"])
    progress = build_progress_model(config["progress_config"])
    wam_cfg = WAMConfig.from_dict(config["model"])
    return build_wam(wam_cfg, progress, int(config["action_dim"]), int(config["state_dim"]), fastwam)


def load_wam_checkpoint(run: Path, checkpoint: Path | None = None) -> tuple[dict[str, Any], ProWAM, Path]:
    """A ``prowam train --stage wam`` run's config, model (weights loaded, eval mode) and checkpoint path."""
    required = ("model", "progress_config", "action_dim", "state_dim", "text_dim")
    ckpt, config, weights = open_checkpoint(Path(run), checkpoint, "wam", required)
    model = build_prowam(config)
    load_weights(model, ckpt, weights)
    model.eval()
    return config, model, ckpt
