"""The stage-1 model: SS-DTPE with its heads (``ProgressModel``), the task text, one builder, one loader.

``build_progress_model`` makes the model a run's ``config.json`` describes; ``load_progress_run``
opens a stage-1 run (its folder, one of its checkpoints, or a checkpoint's ``pretrained_model``
folder) with its weights, frozen, in eval mode. Trainers, evaluators, stage 2 and the LeRobot
plugin all use these two.
"""

from __future__ import annotations

import dataclasses
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from prowam_model.checkpoint import CheckpointError, load_weights, open_checkpoint
from prowam_model.episodes import DataError, EpisodeData
from prowam_model.progress.ss_dtpe import SSDTPE, ProgressState, SSDTPEConfig
from prowam_model.text import TextEncoder


class ProgressOutputs(NamedTuple):
    """What the losses read from one window (``ProgressModel.forward``).

    A NamedTuple, not a dataclass: DDP routes the output tensors it finds with
    ``torch.utils._pytree`` through its backward hook, and pytree does not look inside
    dataclasses (with ``static_graph`` the gradients would then never be all-reduced).
    """

    z: Tensor  # (B, W, P, D) progress tokens Z_t
    logits: Tensor  # (B, W, M) prefix logits
    s_hat: Tensor  # (B, W) expected prefix position
    u: Tensor  # (B, W, Dz) temporal embedding


class ProgressModel(nn.Module):
    """SS-DTPE plus, for the built-in ``learned`` text fallback, the word-embedding table."""

    def __init__(self, cfg: SSDTPEConfig, action_dim: int, vocab_size: int = 0) -> None:
        super().__init__()
        self.encoder = SSDTPE(cfg, action_dim)
        self.text_table = nn.Embedding(vocab_size, cfg.text_dim) if vocab_size else None

    def text(self, features: torch.Tensor) -> torch.Tensor:
        """Token features c_i (B, M, D_text); token ids (B, M, 1) for the learned table."""
        if self.text_table is None:
            return features
        return self.text_table(features[..., 0].long())  # (B, M, D_text)

    def forward(
        self,
        images: Tensor,
        prev_action: Tensor,
        is_first: Tensor,
        text_features: Tensor,
        text_mask: Tensor,
        t_norm: Tensor,
        prefix_mask: Tensor,
        state: ProgressState,
    ) -> tuple[ProgressOutputs, ProgressState]:
        """Encoder and heads over one window (every parameter use, so that DDP sees them all).

        The heads of switched-off objectives run without gradient (their values are only
        logged), so their parameters get no gradient, as when the loss skips them.
        """
        cfg = self.encoder.cfg
        tokens = self.text(text_features)  # (B, M, D_text)
        z, state = self.encoder(images, prev_action, is_first, tokens, text_mask, t_norm, state)  # (B, W, P, D)
        with nullcontext() if cfg.use_sem or cfg.use_ord else torch.no_grad():
            logits = self.encoder.prefix_logits(z, tokens, prefix_mask)  # (B, W, M)
        with nullcontext() if cfg.use_temp else torch.no_grad():
            u = self.encoder.temporal_embedding(z)  # (B, W, Dz)
        return ProgressOutputs(z, logits, self.encoder.expected_position(logits), u), state


@dataclass
class TaskText:
    """Per task, its token features padded to the dataset's prefix width M_max."""

    features: dict[str, torch.Tensor]  # task -> (M_max, D) (ids (M_max, 1) for "learned")
    mask: dict[str, torch.Tensor]  # task -> bool (M_max,)
    vocab_size: int
    dim: int

    def batch(self, tasks: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.stack([self.features[t] for t in tasks]), torch.stack([self.mask[t] for t in tasks])


def task_text(encoder: TextEncoder, episodes: list[EpisodeData], dataset: Path) -> TaskText:
    """Encode each task once; its M must equal the prefix targets' M (same tokenizer)."""
    feats: dict[str, torch.Tensor] = {}
    masks: dict[str, torch.Tensor] = {}
    for ep in episodes:
        if ep.task in feats:
            continue
        enc = encoder.encode(ep.task)
        m, width = int(ep.prefix_mask.sum()), ep.prefix_mask.shape[0]
        if enc.features.shape[0] != m:
            raise DataError(
                f"{dataset}: task {ep.task!r} has {m} prefix positions but text encoder {encoder.name!r} gives "
                f"{enc.features.shape[0]} tokens; rerun `prowam label-prefix --tokenizer` with the encoder's tokenizer"
            )
        padded = torch.zeros(width, enc.features.shape[1])
        padded[:m] = enc.features
        feats[ep.task] = padded
        masks[ep.task] = ep.prefix_mask
    vocab = len(encoder.vocab) if encoder.learned else 0
    return TaskText(feats, masks, vocab, encoder.dim)


def state_tensors(state: ProgressState) -> dict[str, torch.Tensor]:
    """A recurrent state as named tensors (for safetensors)."""
    out = {}
    for f in dataclasses.fields(state):
        value = getattr(state, f.name)
        if isinstance(value, torch.Tensor):
            out[f"state.{f.name}"] = value
        elif isinstance(value, int | float | bool):
            out[f"state.{f.name}"] = torch.tensor(value)
    return out


def state_from_tensors(template: ProgressState, tensors: dict[str, torch.Tensor]) -> ProgressState:
    values = {}
    for f in dataclasses.fields(template):
        key = f"state.{f.name}"
        current = getattr(template, f.name)
        if key not in tensors:
            values[f.name] = current
        elif isinstance(current, torch.Tensor):
            values[f.name] = tensors[key].to(current.device)
        else:
            values[f.name] = type(current)(tensors[key].item())
    return dataclasses.replace(template, **values)


def build_progress_model(run_config: dict[str, Any]) -> ProgressModel:
    """The model described by a run's config.json (weights not loaded)."""
    cfg = SSDTPEConfig.from_dict(run_config["model"])
    return ProgressModel(cfg, int(run_config["action_dim"]), len(run_config.get("text_vocab", {})))


def load_progress_run(path: str | Path, checkpoint: Path | None = None) -> tuple[dict[str, Any], ProgressModel, Path]:
    """A stage-1 run -> (its config, its SS-DTPE with the weights loaded, in eval mode, the checkpoint).

    ``path`` is the run folder (``checkpoint``, or else ``checkpoints/last``), one of its
    checkpoints, or a checkpoint's ``pretrained_model`` folder.
    """
    path = Path(path)
    if path.name == "pretrained_model":
        path = path.parent
    if checkpoint is None and (path / "pretrained_model").is_dir():  # a checkpoint: RUN/checkpoints/<step>
        path, checkpoint = path.parent.parent, path
    required = ("model", "action_dim", "text_encoder", "dataset")
    try:
        ckpt, config, weights = open_checkpoint(path, checkpoint, "progress", required)
    except FileNotFoundError as err:
        raise CheckpointError(f"{path}: not a stage-1 run ({err})") from err
    model = build_progress_model(config)
    load_weights(model, ckpt, weights)
    model.eval()
    return config, model, ckpt
