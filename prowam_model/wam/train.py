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
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from prowam_data.tomlconfig import dataclass_from, read_toml
from prowam_model import distributed as dist
from prowam_model import training
from prowam_model.checkpoint import CheckpointError, save_checkpoint
from prowam_model.progress.model import load_progress_run
from prowam_model.wam.anchors import anchor_statistics, phase_threshold
from prowam_model.wam.data import FrameSampler, attach_anchors, attach_latents, collate, prepare, wam_frames
from prowam_model.wam.ee_actions import GRIPPER_COLUMN
from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.latents import load_autoencoder, save_autoencoder, train_autoencoder
from prowam_model.wam.model import build_wam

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
        if self.precision not in training.PRECISIONS:
            raise ValueError(f"precision = {self.precision!r} must be one of {training.PRECISIONS}")
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)} must be >= 1")
        if not self.state_noise_std >= 0.0:
            raise ValueError(f"state_noise_std = {self.state_noise_std} must be >= 0")
        if self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps = {self.warmup_steps} must be below steps = {self.steps}")


def load_wam_config(path: Path | None) -> tuple[WAMConfig, WAMTrainConfig]:
    """[model] (any WAMConfig field), [model.hpim], [model.flow], [model.autoencoder] and [train] from TOML."""
    if path is None:  # the CPU default, as configs/wam_cpu.toml
        return WAMConfig(), WAMTrainConfig()
    table = read_toml(Path(path), WAMTrainConfigError, {"model", "train"})
    model_cfg = dataclass_from(WAMConfig, table.get("model", {}), "model", Path(path), WAMTrainConfigError)
    train_cfg = dataclass_from(WAMTrainConfig, table.get("train", {}), "train", Path(path), WAMTrainConfigError)
    return model_cfg, train_cfg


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
) -> training.TrainResult:
    """Train the WAM + HPIM on ``dataset`` into ``run`` with the frozen SS-DTPE of ``progress_run``.

    Under torchrun every process calls this (it joins and leaves the process group itself);
    every rank returns the same result.
    """
    run = Path(run)
    with training.training_run(run, device) as dev:
        return _train(dataset, run, Path(progress_run), model_cfg, train_cfg, dev, resume, progress, stop_after)


def fit_latent_encoder(
    run: Path, wam: JointWAM, frames: dict[int, torch.Tensor], train_ids: list[int], progress: bool
) -> None:
    """latent = "autoencoder": load the run's trained autoencoder (``RUN/autoencoder/``) or train one on the
    training episodes' frames and save it there; either way it is copied into ``wam.latents``, frozen."""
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
) -> training.TrainResult:
    from lerobot.utils.random_utils import set_seed  # lazy: LeRobot's utils import its package (start-up)

    set_seed(train_cfg.seed)
    main = dist.is_main()
    rows = dist.shard_rows(train_cfg.batch_size)  # this rank's block of the global batch
    p_config, progress_model, p_ckpt = load_progress_run(progress_run)
    data, text = prepare(dataset, p_config, progress_model, model_cfg.action_space)
    train_ids = [int(i) for i in p_config["train_episodes"]]
    val_ids = [int(i) for i in p_config["val_episodes"]]
    train_eps = [e for e in data.episodes if e.base.episode_index in train_ids]
    if not train_eps:
        raise CheckpointError(f"{progress_run}: none of its training episodes {train_ids} is in {dataset}")
    mean_length = float(sum(e.length for e in train_eps) / len(train_eps))
    model_cfg = dataclasses.replace(model_cfg, mean_episode_length=mean_length)
    action_dim, state_dim = train_eps[0].action.shape[1], train_eps[0].state.shape[1]
    dtype = training.dtype_of(train_cfg.precision)
    model = build_wam(model_cfg, progress_model, action_dim, state_dim)
    wam = model.wam
    trainable = [p for p in wam.parameters() if p.requires_grad]  # not the frozen latent encoder
    opt = torch.optim.AdamW(trainable, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    config = {
        "stage": "wam",
        "dataset": str(Path(dataset).resolve()),
        "model": model_cfg.to_dict(),
        "train": dataclasses.asdict(train_cfg),
        "action_dim": action_dim,
        "state_dim": state_dim,
        "text_dim": wam.text_dim,
        "image_key": data.image_key,
        "progress_run": str(progress_run.resolve()),
        "progress_checkpoint": str(p_ckpt),
        "progress_config": p_config,
        "state_norm": data.state_norm.to_dict(),
        "action_norm": data.action_norm.to_dict(),
        **({"ee_actions": data.ee.to_dict()} if data.ee is not None else {}),
        **({"joint_action_norm": data.joint_action_norm.to_dict()} if data.joint_action_norm is not None else {}),
        "train_episodes": train_ids,
        "val_episodes": val_ids,
    }
    sched = torch.optim.lr_scheduler.LambdaLR(opt, training.cosine_schedule(train_cfg.warmup_steps, train_cfg.steps))
    start = 0
    ckpt = dist.run_on_main(training.prepare_run, run, resume, config)  # every rank resumes from rank 0's choice
    frames = wam_frames(dataset, train_eps, data.image_key, model_cfg.image_size)
    fit_latent_encoder(run, wam, frames, train_ids, progress and main)
    attach_latents(train_eps, frames, wam.latents)  # frozen: every frame's latents once, on the CPU
    threshold = None
    if model_cfg.anchor_frame:  # the gripper command's midpoint (normalised), from the training frames
        if action_dim <= GRIPPER_COLUMN:
            raise CheckpointError(f"{dataset}: wam.anchor_frame needs a gripper command in the actions")
        threshold = phase_threshold(torch.cat([e.action[:, GRIPPER_COLUMN] for e in train_eps]).numpy())
    attach_anchors(dataset, train_eps, model_cfg, threshold)
    if model_cfg.anchors and ckpt is None:  # planes and normalisation of the anchor tokens, from training anchors
        height, mean, std = anchor_statistics(np.stack([e.anchor_pos for e in train_eps]), model_cfg.anchors)
        wam.anchor_height.copy_(torch.from_numpy(height))
        wam.anchor_mean.copy_(torch.from_numpy(mean))
        wam.anchor_std.copy_(torch.from_numpy(std))
    if model_cfg.anchor_frame and ckpt is None:  # the normalisers of the positions the anchor frame shifts
        wam.frame_mean.copy_(torch.from_numpy(np.stack([data.action_norm.mean[:3], data.state_norm.mean[-3:]])))
        wam.frame_std.copy_(torch.from_numpy(np.stack([data.action_norm.std[:3], data.state_norm.std[-3:]])))
        wam.phase_threshold.fill_(float(threshold))  # type: ignore[arg-type]
    del frames
    model.to(dev, dtype)
    if ckpt is not None:
        start, _ = training.resume_from(ckpt, model, opt, sched)
        model.freeze_progress()
        logger.info("resumed %s at step %d", run, start)
    if train_cfg.compile:
        wam.compile()  # in place: parameter names (checkpoints) unchanged
    wam_ddp = dist.wrap_ddp(wam, dev)
    scale = dist.grad_scale()  # DDP averages over ranks; the shares must be summed
    sampler = FrameSampler(train_eps, train_cfg.batch_size, train_cfg.seed)

    def step_fn(step: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        picks = sampler.at(step)[rows.start : rows.stop]
        batch = collate(train_eps, picks, model_cfg, text, progress_model, mean_length).to(dev, dtype)
        gen = torch.Generator(device=dev).manual_seed(train_cfg.seed * 1_000_003 + step)
        noise = wam.draw_noise(train_cfg.batch_size, action_dim, dev, gen)  # the global batch's noise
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
        return {"total": out.loss, **out.parts}, grad_norm

    def save_fn(steps_done: int) -> None:
        dist.on_main(save_checkpoint, run, steps_done, model, config, opt, {}, {"lr": sched.get_last_lr()[0]})

    end = train_cfg.steps if stop_after is None else min(train_cfg.steps, stop_after)
    model.train()
    losses, loop_s = training.train_loop(
        run=run, start=start, end=end, total=train_cfg.steps, step_fn=step_fn, save_fn=save_fn, sched=sched,
        log_every=train_cfg.log_every, checkpoint_every=train_cfg.checkpoint_every, desc="Training WAM",
        postfix={"loss": "total", "act": "act", "vid": "vid", **({"anchor": "anchor"} if model_cfg.anchors else {})},
        progress=progress,
    )  # fmt: skip
    dist.barrier()  # rank 0's last checkpoint is written before any rank returns
    return training.TrainResult(run, end, losses, train_ids, val_ids, loop_s=loop_s)
