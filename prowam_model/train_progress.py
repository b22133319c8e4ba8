"""Stage 1: train SS-DTPE alone on a labeled dataset (``prowam train --stage progress``).

AdamW (lr 1e-4, weight decay 1e-2 in the paper), cosine schedule, gradient clipping at
1.0, truncated backprop through time across windows (the recurrent state is carried,
detached, from one window of a batch row to the next), periodic checkpoints and
``--resume``. The run directory holds ``config.json`` (everything needed to rebuild
the model), ``split.json`` (held-out episodes), ``log.jsonl`` and ``checkpoints/``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from prowam_model.checkpoint import last_checkpoint, load_training_state, load_weights, save_checkpoint
from prowam_model.data import EpisodeData, Window, WindowStream, load_episodes, split_episodes, write_split
from prowam_model.losses import loss_ord, loss_sem, loss_temp, ss_dtpe_loss
from prowam_model.ss_dtpe import SSDTPE, ProgressState, SSDTPEConfig
from prowam_model.text import TextEncoder, load_text_encoder

logger = logging.getLogger(__name__)

PRESETS = ("cpu", "paper")


class TrainConfigError(ValueError):
    """A training config that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class TrainConfig:
    """Every optimisation hyper-parameter of stage 1."""

    steps: int = 300  # optimizer steps
    batch_size: int = 8  # B: batch rows, each walking whole episodes
    window: int = 16  # W: frames per truncated-backprop window
    lr: float = 1e-4  # AdamW learning rate (paper)
    weight_decay: float = 1e-2  # AdamW weight decay (paper)
    warmup_steps: int = 0  # linear warm-up before the cosine decay
    grad_clip: float = 1.0  # max gradient norm (paper)
    seed: int = 0
    val_fraction: float = 0.2  # held-out episodes (at least one)
    checkpoint_every: int = 100
    log_every: int = 10
    image_key: str = ""  # camera feature; "" = the dataset's first camera
    text_encoder: str = "minilm"  # "minilm", a local HF model folder, or "learned"

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "window", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)} must be >= 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction = {self.val_fraction} must be in (0, 1)")
        if self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps = {self.warmup_steps} must be below steps = {self.steps}")


def load_config(path: Path | None) -> tuple[SSDTPEConfig, TrainConfig]:
    """[model] (``preset = "cpu" | "paper"`` plus any SSDTPEConfig field) and [train] from TOML."""
    from prowam_data.tomlconfig import check_keys, dataclass_from

    if path is None:  # the CPU default, as configs/progress_cpu.toml
        return SSDTPEConfig.cpu_preset(), TrainConfig(steps=1200, lr=1e-3, checkpoint_every=200)
    try:
        table = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise TrainConfigError(f"{path}: cannot read config ({err.strerror or err})") from err
    except tomllib.TOMLDecodeError as err:
        raise TrainConfigError(f"{path}: not valid TOML ({err})") from err
    check_keys(TrainConfigError, Path(path), "top level", table, {"model", "train"})
    model_table = dict(table.get("model", {}))
    preset = model_table.pop("preset", "cpu")
    if preset not in PRESETS:
        raise TrainConfigError(f"{path}: [model] preset = {preset!r}; expected one of {PRESETS}")
    base = SSDTPEConfig.cpu_preset() if preset == "cpu" else SSDTPEConfig()
    checked = dataclass_from(SSDTPEConfig, model_table, "model", Path(path), TrainConfigError)
    model_cfg = dataclasses.replace(base, **{k: getattr(checked, k) for k in model_table})
    train_cfg = dataclass_from(TrainConfig, table.get("train", {}), "train", Path(path), TrainConfigError)
    return model_cfg, train_cfg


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
    from prowam_model.data import DataError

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


def window_losses(
    model: ProgressModel, cfg: SSDTPEConfig, win: Window, text: TaskText, state: ProgressState, device: torch.device
) -> tuple[dict[str, torch.Tensor], ProgressState]:
    """L_sem, L_ord, L_temp and their weighted sum on one window."""
    b, w = win.valid.shape
    tokens, tmask = text.batch(win.tasks)
    tokens = model.text(tokens.to(device))  # (B, M, D_text)
    tmask = tmask.to(device)
    z, state = model.encoder(
        win.images.to(device),
        win.prev_action.to(device),
        win.is_first.to(device),
        tokens,
        tmask,
        win.t_norm.to(device),
        state,
    )  # z: (B, W, P, D)
    logits = model.encoder.prefix_logits(z, tokens, win.prefix_mask.to(device))  # (B, W, M)
    m = logits.shape[-1]
    valid = win.valid.to(device)
    parts = {
        "sem": loss_sem(
            logits.reshape(b * w, m),
            win.prefix_target.to(device).reshape(b * w, m),
            win.prefix_mask.to(device)[:, None, :].expand(b, w, m).reshape(b * w, m),
            valid.reshape(b * w),
        ),
        "ord": loss_ord(model.encoder.expected_position(logits), valid[:, 1:] & valid[:, :-1]),
        "temp": loss_temp(
            model.encoder.temporal_embedding(z).reshape(b * w, -1),
            win.episode.to(device)[:, None].expand(b, w).reshape(b * w),
            win.t.to(device).reshape(b * w),
            win.r.to(device).reshape(b * w),
            valid.reshape(b * w),
            cfg.tau_c,
            cfg.delta_neg,
            cfg.delta_r,
        ),
    }
    parts["total"] = ss_dtpe_loss(parts, cfg)
    return parts, state


def cosine_schedule(cfg: TrainConfig) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return factor


@dataclass
class TrainResult:
    run: Path
    steps: int
    losses: list[dict[str, float]]  # every log_every steps
    train_episodes: list[int]
    val_episodes: list[int]


def train_progress(
    dataset: Path,
    run: Path,
    model_cfg: SSDTPEConfig,
    train_cfg: TrainConfig,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
) -> TrainResult:
    """Train SS-DTPE on ``dataset`` into ``run``; ``stop_after`` ends early (tests of resume)."""
    from prowam_data.fsutil import exclusive_lock

    run = Path(run)
    with exclusive_lock(run):  # one trainer per run directory
        return _train(dataset, run, model_cfg, train_cfg, device, resume, progress, stop_after)


def _train(
    dataset: Path,
    run: Path,
    model_cfg: SSDTPEConfig,
    train_cfg: TrainConfig,
    device: str,
    resume: bool,
    progress: bool,
    stop_after: int | None,
) -> TrainResult:
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    dev = torch.device(device)
    set_seed(train_cfg.seed)
    episodes = load_episodes(dataset, train_cfg.image_key or None, tuple(model_cfg.image_size))
    text_encoder = load_text_encoder(train_cfg.text_encoder)
    if not text_encoder.learned:
        model_cfg = dataclasses.replace(model_cfg, text_dim=text_encoder.dim)
    train_ids, val_ids = split_episodes([e.episode_index for e in episodes], train_cfg.val_fraction, train_cfg.seed)
    train_eps = [e for e in episodes if e.episode_index in train_ids]
    text = task_text(text_encoder, episodes, dataset)
    stream = WindowStream(train_eps, train_cfg.batch_size, train_cfg.window, train_cfg.seed)
    model_cfg = dataclasses.replace(model_cfg, mean_episode_length=stream.mean_length)
    action_dim = episodes[0].prev_action.shape[1]
    model = ProgressModel(model_cfg, action_dim, text.vocab_size).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    config = {
        "stage": "progress",
        "dataset": str(Path(dataset).resolve()),
        "model": model_cfg.to_dict(),
        "train": dataclasses.asdict(train_cfg),
        "action_dim": action_dim,
        "text_encoder": text_encoder.name,
        "text_vocab": dict(text_encoder.vocab) if text_encoder.learned else {},
        "image_key": train_cfg.image_key,
        "train_episodes": train_ids,
        "val_episodes": val_ids,
    }
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_schedule(train_cfg))
    state = model.encoder.initial_state(train_cfg.batch_size, dev)
    start = 0
    ckpt = last_checkpoint(run) if resume else None
    if ckpt is not None:
        load_weights(model, ckpt)
        loop, extra = load_training_state(ckpt, opt)  # restores the scheduled lr of that step too
        start = int(loop["step"])
        sched.last_epoch = start
        state = state_from_tensors(state, extra)
        logger.info("resumed %s at step %d", run, start)
    elif run.exists() and any(run.iterdir()) and not resume:
        raise FileExistsError(f"{run}: run directory is not empty; pass --resume to continue it")
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    write_split(run / "split.json", train_ids, val_ids, train_cfg.seed)
    losses: list[dict[str, float]] = []
    end = train_cfg.steps if stop_after is None else min(train_cfg.steps, stop_after)
    bar = tqdm(
        range(start, end),
        desc="Training SS-DTPE",
        unit="step",
        disable=not progress,
        initial=start,
        total=train_cfg.steps,
    )
    model.train()
    with (run / "log.jsonl").open("a") as log:
        for step in bar:
            win = stream.at(step)
            parts, state = window_losses(model, model_cfg, win, text, state, dev)
            opt.zero_grad(set_to_none=True)
            parts["total"].backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
            opt.step()
            sched.step()
            state = state.detach()
            if (step + 1) % train_cfg.log_every == 0 or step == start:
                row = {
                    "step": step + 1,
                    "lr": sched.get_last_lr()[0],
                    "grad_norm": float(grad_norm),
                    **{k: float(v.detach()) for k, v in parts.items()},
                }
                losses.append(row)
                log.write(json.dumps(row) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{row['total']:.3f}", sem=f"{row['sem']:.3f}", temp=f"{row['temp']:.3f}")
            if (step + 1) % train_cfg.checkpoint_every == 0 or step + 1 == train_cfg.steps:
                save_checkpoint(run, step + 1, model, config, opt, state_tensors(state), {"lr": sched.get_last_lr()[0]})
    return TrainResult(run, end, losses, train_ids, val_ids)


def build_model(run_config: dict[str, Any]) -> ProgressModel:
    """The model described by a run's config.json (weights not loaded)."""
    cfg = SSDTPEConfig.from_dict(run_config["model"])
    return ProgressModel(cfg, int(run_config["action_dim"]), len(run_config.get("text_vocab", {})))
