"""Stage 2: the joint WAM with HPIM on a frozen SS-DTPE (``prowam train --stage wam --progress RUN1``).

Loss L_act + L_vid + lambda_gate L_gate (eq:hpim_training_objective); the SS-DTPE of the
stage-1 run is loaded, frozen (``requires_grad`` off, eval mode) and copied into the stage-2
checkpoint, so a stage-2 run is self-contained for eval and online use. Its Z_t are computed
once per episode and cached. Same optimizer, schedule, clipping, checkpoint and resume rules
as stage 1; the held-out episodes are those of the stage-1 run (the progress encoder never
saw them either).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
import tomllib
from contextlib import ExitStack, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from prowam_model import distributed as dist
from prowam_model.checkpoint import (
    CheckpointError,
    last_checkpoint,
    load_training_state,
    load_weights,
    open_checkpoint,
    refuse_non_empty,
    save_checkpoint,
)
from prowam_model.data import load_episodes
from prowam_model.train_progress import ProgressModel, TaskText, TrainResult, build_model, cosine_schedule, task_text
from prowam_model.wam import JointWAM, WAMConfig
from prowam_model.wam_data import (
    FrameSampler,
    Normalizer,
    WAMDataset,
    WAMEpisode,
    attach_latents,
    collate,
    load_wam_dataset,
)

logger = logging.getLogger(__name__)


class WAMTrainConfigError(ValueError):
    """A stage-2 config that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class WAMTrainConfig:
    """Every optimisation hyper-parameter of stage 2."""

    steps: int = 1500  # optimizer steps
    batch_size: int = 32  # frames per step
    lr: float = 1e-3  # AdamW learning rate (paper: 1e-4 for the full-size model)
    weight_decay: float = 1e-2  # AdamW weight decay (paper)
    warmup_steps: int = 50  # linear warm-up before the cosine decay
    grad_clip: float = 1.0  # max gradient norm (paper)
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 25
    # Speed (meant for GPUs): "fp32" | "bf16" (autocast of the forward) | "fp64" (exactness checks, slow).
    precision: str = "fp32"
    compile: bool = False  # torch.compile the WAM
    # Augmentation (not in the paper): N(0, std^2) on the normalised proprioception of every training frame,
    # so that the policy cannot tell where it is in a demonstration from the exact joint state alone.
    state_noise_std: float = 0.0

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "bf16", "fp64"):
            raise ValueError(f"precision = {self.precision!r} must be one of ('fp32', 'bf16', 'fp64')")
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)} must be >= 1")
        if not self.state_noise_std >= 0.0:
            raise ValueError(f"state_noise_std = {self.state_noise_std} must be >= 0")
        if self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps = {self.warmup_steps} must be below steps = {self.steps}")


def load_wam_config(path: Path | None) -> tuple[WAMConfig, WAMTrainConfig]:
    """[model] (any WAMConfig field), [model.hpim], [model.flow] and [train] from TOML."""
    from prowam_data.tomlconfig import check_keys, dataclass_from
    from prowam_model.flow import FlowConfig
    from prowam_model.hpim import HPIMConfig
    from prowam_model.latents import AutoencoderConfig

    if path is None:  # the CPU default, as configs/wam_cpu.toml
        return WAMConfig(), WAMTrainConfig()
    try:
        table = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise WAMTrainConfigError(f"{path}: cannot read config ({err.strerror or err})") from err
    except tomllib.TOMLDecodeError as err:
        raise WAMTrainConfigError(f"{path}: not valid TOML ({err})") from err
    check_keys(WAMTrainConfigError, Path(path), "top level", table, {"model", "train"})
    model = dict(table.get("model", {}))
    hpim = dataclass_from(HPIMConfig, model.pop("hpim", {}), "model.hpim", Path(path), WAMTrainConfigError)
    flow = dataclass_from(FlowConfig, model.pop("flow", {}), "model.flow", Path(path), WAMTrainConfigError)
    ae_table = model.pop("autoencoder", {})
    ae = dataclass_from(AutoencoderConfig, ae_table, "model.autoencoder", Path(path), WAMTrainConfigError)
    checked = dataclass_from(WAMConfig, model, "model", Path(path), WAMTrainConfigError)
    model_cfg = dataclasses.replace(checked, hpim=hpim, flow=flow, autoencoder=ae)
    train_cfg = dataclass_from(WAMTrainConfig, table.get("train", {}), "train", Path(path), WAMTrainConfigError)
    return model_cfg, train_cfg


class ProWAM(nn.Module):
    """The frozen SS-DTPE (``progress``) and the joint WAM with HPIM (``wam``), saved together."""

    def __init__(self, progress: ProgressModel, wam: JointWAM) -> None:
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


def load_progress_run(run: Path) -> tuple[dict[str, Any], ProgressModel, Path]:
    """The stage-1 run's config, its SS-DTPE (weights loaded, frozen) and checkpoint path."""
    from prowam_model.eval_progress import load_run

    try:
        return load_run(Path(run))
    except FileNotFoundError as err:
        raise CheckpointError(f"{run}: not a stage-1 run ({err})") from err


def build_prowam(config: dict[str, Any]) -> ProWAM:
    """The model a stage-2 config.json describes (weights not loaded)."""
    progress = build_model(config["progress_config"])
    wam_cfg = WAMConfig.from_dict(config["model"])
    pc = progress.encoder.cfg
    wam = JointWAM(
        wam_cfg,
        action_dim=int(config["action_dim"]),
        state_dim=int(config["state_dim"]),
        text_dim=int(config["text_dim"]),
        progress_dim=pc.hidden,
        progress_tokens=pc.progress_tokens,
    )
    return ProWAM(progress, wam)


def load_wam_run(run: Path, checkpoint: Path | None = None) -> tuple[dict[str, Any], ProWAM, Path]:
    """A stage-2 run's config, model (eval mode) and checkpoint path.

    Also opens a ``lerobot-train --policy.type=prowam`` checkpoint (its ``pretrained_model``
    folder, the checkpoint above it, or the training output folder), converted by
    ``lerobot_policy_prowam.convert``.
    """
    from lerobot_policy_prowam.convert import lerobot_prowam_folder, load_lerobot_prowam

    run = Path(run)
    folder = lerobot_prowam_folder(Path(checkpoint) if checkpoint else run)
    if folder is not None:
        return load_lerobot_prowam(folder)
    required = ("model", "progress_config", "action_dim", "state_dim", "text_dim")
    ckpt, config, weights = open_checkpoint(run, checkpoint, "wam", required)
    model = build_prowam(config)
    load_weights(model, ckpt, weights)
    model.eval()
    return config, model, ckpt


def train_wam(
    dataset: Path,
    run: Path,
    progress_run: Path,
    model_cfg: WAMConfig,
    train_cfg: WAMTrainConfig,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
) -> TrainResult:
    """Train the WAM + HPIM on ``dataset`` into ``run`` with the frozen SS-DTPE of ``progress_run``.

    Under torchrun every process calls this (it joins and leaves the process group itself);
    every rank returns the same result.
    """
    from prowam_data.fsutil import exclusive_lock

    run = Path(run)
    with dist.distributed_run(device), ExitStack() as stack:
        dist.run_on_main(stack.enter_context, exclusive_lock(run))  # one trainer per run directory
        return _train(
            dataset, run, Path(progress_run), model_cfg, train_cfg, dist.device_for(device), resume, progress,
            stop_after,
        )  # fmt: skip


def prepare(dataset: Path, p_config: dict[str, Any], progress_model: ProgressModel) -> tuple[WAMDataset, TaskText]:
    """The dataset with its cached Z_t and the task text, for the SS-DTPE of ``p_config`` (training and eval)."""
    from prowam_model.eval_progress import _text_encoder

    image_size = progress_model.encoder.cfg.image_size
    image_key = p_config.get("image_key") or None
    episodes = load_episodes(dataset, image_key, image_size)
    text = task_text(_text_encoder(p_config), episodes, dataset)
    return load_wam_dataset(dataset, episodes, image_key, progress_model, text), text


def wam_frames(
    dataset: Path, episodes: list[WAMEpisode], image_key: str, image_size: tuple[int, int]
) -> dict[int, torch.Tensor]:
    """The frames (uint8 (T, 3, H, W)) of ``episodes`` at the WAM's ``image_size``, by episode index."""
    if tuple(episodes[0].base.images.shape[-2:]) == tuple(image_size):  # the SS-DTPE's own frames
        return {e.base.episode_index: e.base.images for e in episodes}
    wanted = {e.base.episode_index for e in episodes}
    return {
        e.episode_index: e.images for e in load_episodes(dataset, image_key, image_size) if e.episode_index in wanted
    }


def cache_latents(dataset: Path, data: WAMDataset, episodes: list[WAMEpisode], wam: nn.Module) -> None:
    """The frozen latents of every frame of ``episodes``, computed once (``WAMEpisode.latents``), when the
    backbone is the small one (Fast-WAM encodes its pixel frames itself)."""
    if isinstance(wam, JointWAM):
        attach_latents(episodes, wam_frames(dataset, episodes, data.image_key, wam.cfg.image_size), wam.latents)


def fit_latent_encoder(
    run: Path, wam: JointWAM, frames: dict[int, torch.Tensor], train_ids: list[int], progress: bool
) -> None:
    """latent = "autoencoder": load the run's trained autoencoder (``RUN/autoencoder/``) or train one on the
    training episodes' frames and save it there; either way it is copied into ``wam.latents``, frozen."""
    from prowam_model.train_latents import load_autoencoder, save_autoencoder, train_autoencoder

    cfg = wam.cfg
    if cfg.latent != "autoencoder":
        return
    folder = run / "autoencoder"
    ae = load_autoencoder(folder, cfg.autoencoder, cfg.image_size)
    if ae is None:
        x = torch.cat([frames[i] for i in train_ids])  # (N, 3, H, W) training frames only
        ae, losses = train_autoencoder(x, cfg.autoencoder, cfg.image_size, progress=progress)
        dist.on_main(save_autoencoder, folder, ae, losses, {"train_episodes": train_ids, "frames": int(x.shape[0])})
    else:
        logger.info("%s: reusing the trained autoencoder", folder)
    wam.latents.load_state_dict(ae.state_dict())


def _train(
    dataset: Path,
    run: Path,
    progress_run: Path,
    model_cfg: WAMConfig,
    train_cfg: WAMTrainConfig,
    dev: torch.device,
    resume: bool,
    progress: bool,
    stop_after: int | None,
) -> TrainResult:
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    set_seed(train_cfg.seed)
    main = dist.is_main()
    rows = dist.shard_rows(train_cfg.batch_size)  # this rank's block of the global batch
    p_config, progress_model, p_ckpt = load_progress_run(progress_run)
    data, text = prepare(dataset, p_config, progress_model)
    train_ids = [int(i) for i in p_config["train_episodes"]]
    val_ids = [int(i) for i in p_config["val_episodes"]]
    train_eps = [e for e in data.episodes if e.base.episode_index in train_ids]
    if not train_eps:
        raise CheckpointError(f"{progress_run}: none of its training episodes {train_ids} is in {dataset}")
    mean_length = float(sum(e.length for e in train_eps) / len(train_eps))
    model_cfg = dataclasses.replace(model_cfg, mean_episode_length=mean_length)
    first = train_eps[0]
    pc = progress_model.encoder.cfg
    wam = JointWAM(
        model_cfg,
        action_dim=first.action.shape[1],
        state_dim=first.state.shape[1],
        text_dim=pc.text_dim,
        progress_dim=pc.hidden,
        progress_tokens=pc.progress_tokens,
    )
    dtype = torch.float64 if train_cfg.precision == "fp64" else torch.float32
    model = ProWAM(progress_model, wam)
    trainable = [p for p in model.wam.parameters() if p.requires_grad]  # not the frozen latent encoder
    opt = torch.optim.AdamW(trainable, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    config = {
        "stage": "wam",
        "dataset": str(Path(dataset).resolve()),
        "model": model_cfg.to_dict(),
        "train": dataclasses.asdict(train_cfg),
        "action_dim": first.action.shape[1],
        "state_dim": first.state.shape[1],
        "text_dim": wam.text_dim,
        "image_key": data.image_key,
        "progress_run": str(progress_run.resolve()),
        "progress_checkpoint": str(p_ckpt),
        "progress_config": p_config,
        "state_norm": data.state_norm.to_dict(),
        "action_norm": data.action_norm.to_dict(),
        "train_episodes": train_ids,
        "val_episodes": val_ids,
    }
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_schedule(train_cfg))  # type: ignore[arg-type]
    start = 0
    ckpt = dist.run_on_main(_prepare_run, run, resume, config)  # every rank resumes from rank 0's choice
    frames = wam_frames(dataset, train_eps, data.image_key, model_cfg.image_size)
    fit_latent_encoder(run, wam, frames, train_ids, progress and main)
    attach_latents(train_eps, frames, wam.latents)  # frozen: every frame's latents once, on the CPU
    del frames
    model.to(dev, dtype)
    if ckpt is not None:
        load_weights(model, ckpt)
        model.freeze_progress()
        loop, _ = load_training_state(ckpt, opt)
        start = int(loop["step"])
        sched.last_epoch = start
        logger.info("resumed %s at step %d", run, start)
    if train_cfg.compile:
        model.wam.compile()  # in place: parameter names (checkpoints) unchanged
    wam_ddp = dist.wrap_ddp(model.wam, dev)
    scale = dist.grad_scale()  # DDP averages over ranks; the shares must be summed
    sampler = FrameSampler(train_eps, train_cfg.batch_size, train_cfg.seed)
    losses: list[dict[str, float]] = []
    end = train_cfg.steps if stop_after is None else min(train_cfg.steps, stop_after)
    bar = tqdm(range(start, end), desc="Training WAM", unit="step", disable=not (progress and main), initial=start,
               total=train_cfg.steps)  # fmt: skip
    model.train()
    action_dim = first.action.shape[1]
    loop_start = time.perf_counter()
    with (run / "log.jsonl").open("a") if main else nullcontext() as log:
        for step in bar:
            picks = sampler.at(step)[rows.start : rows.stop]
            batch = collate(train_eps, picks, model_cfg, text, progress_model, mean_length).to(dev, dtype)
            gen = torch.Generator(device=dev).manual_seed(train_cfg.seed * 1_000_003 + step)
            noise = model.wam.draw_noise(train_cfg.batch_size, action_dim, dev, gen)  # the global batch's noise
            noise = noise.rows(slice(rows.start, rows.stop)).to(dtype)
            if train_cfg.state_noise_std > 0.0:  # the global batch's draw, sliced per rank like the flow noise
                jitter = torch.randn(train_cfg.batch_size, batch.state.shape[1], device=dev, generator=gen)
                batch.state = batch.state + train_cfg.state_noise_std * jitter[rows.start : rows.stop].to(dtype)
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=train_cfg.precision == "bf16"):
                out = wam_ddp(batch, noise=noise, masked_mean=dist.global_masked_mean)
            opt.zero_grad(set_to_none=True)
            (out.loss.float() * scale).backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(trainable, train_cfg.grad_clip)
            opt.step()
            sched.step()
            if (step + 1) % train_cfg.log_every == 0 or step == start:
                row = {
                    "step": step + 1,
                    "lr": sched.get_last_lr()[0],
                    "grad_norm": float(grad_norm),
                    "total": float(out.loss.detach()),
                    **{k: float(v.detach()) for k, v in out.parts.items()},
                }  # the global batch's values, the same on every rank
                losses.append(row)
                if log is not None:
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                bar.set_postfix(loss=f"{row['total']:.3f}", act=f"{row['act']:.3f}", vid=f"{row['vid']:.3f}")
            if (step + 1) % train_cfg.checkpoint_every == 0 or step + 1 == train_cfg.steps:
                dist.on_main(save_checkpoint, run, step + 1, model, config, opt, {}, {"lr": sched.get_last_lr()[0]})
    dist.barrier()  # rank 0's last checkpoint is written before any rank returns
    return TrainResult(run, end, losses, train_ids, val_ids, loop_s=time.perf_counter() - loop_start)


def _prepare_run(run: Path, resume: bool, config: dict[str, Any]) -> Path | None:
    """Rank 0: the checkpoint to resume from, after refusing a non-empty run without ``resume``."""
    if not resume:
        refuse_non_empty(run)
    ckpt = last_checkpoint(run) if resume else None
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return ckpt


def normalizers(config: dict[str, Any]) -> tuple[Normalizer, Normalizer]:
    """(state, action) normalisers recorded in a stage-2 config."""
    return Normalizer.from_dict(config["state_norm"]), Normalizer.from_dict(config["action_norm"])
