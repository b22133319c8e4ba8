"""Stage 1: train SS-DTPE alone on a labeled dataset (``prowam train --stage progress``).

AdamW (lr 1e-4, weight decay 1e-2 in the paper), cosine schedule, gradient clipping at
1.0, truncated backprop through time across windows (the recurrent state is carried,
detached, from one window of a batch row to the next), periodic checkpoints and
``--resume``. The run directory holds ``config.json`` (everything needed to rebuild
the model), ``split.json`` (held-out episodes), ``log.jsonl`` and ``checkpoints/``.

With ``restarts = N > 1`` (not in the paper) the run trains N candidates, with seeds
seed, seed + 1, ... and the held-out episodes of the first, in ``RUN/restarts/seedS/``;
each is scored by the training objective of its final weights on the first
``restart_score_windows`` windows of the seed-``seed`` training stream (training
episodes only, the same windows for every candidate), and the lowest score is kept:
its files are copied to ``RUN/`` and ``RUN/restarts.json`` records every score.

Several processes (CPU or GPUs) train one run through torch.distributed::

    torchrun --standalone --nproc_per_node 2 -m prowam_cli train DS --stage progress --out RUN

Each rank takes a contiguous block of the B batch rows (``distributed.shard_rows``; B
must be a multiple of the process count) and keeps those rows' recurrent states; the
model runs in DistributedDataParallel. The result equals one process on the same B
(tests/prowam_model/progress/test_distributed.py): L_sem and L_ord are masked means over the
global count of valid frames, L_temp's anchors see the candidates of the whole global
batch (``all_gather_cat``, differentiable), and the loss is multiplied by the world size
before backward because DDP averages gradients (see ``prowam_model/distributed.py``).
Rank 0 alone takes the run lock and writes the run files, the log and the checkpoints;
a checkpoint holds all B rows' states, so a run resumes on any number of processes.

``precision = "bf16"`` autocasts the forward to bfloat16 (weights, optimizer and the
losses stay float32); it is meant for GPUs and is allowed on CPU, where it is usually
slower. ``"fp64"`` trains in float64 throughout, for exactness checks: the distributed
test compares parameters in float64, because float32 rounding noise on parameters
whose true gradient is 0 (attention key biases) is blown up by Adam to ~1e-5.
``compile = true`` runs the model through ``torch.compile`` (GPU; on CPU it needs a C++
compiler and the first steps take minutes).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from prowam_data.tomlconfig import dataclass_from, read_toml
from prowam_model import distributed as dist
from prowam_model import training
from prowam_model.checkpoint import refuse_non_empty, save_checkpoint
from prowam_model.episodes import EpisodeData, load_episodes, split_episodes, write_split
from prowam_model.progress.data import Window, WindowStream
from prowam_model.progress.losses import TempKeys, loss_ord, loss_sem, loss_temp, ss_dtpe_loss
from prowam_model.progress.model import ProgressModel, TaskText, state_from_tensors, state_tensors, task_text
from prowam_model.progress.ss_dtpe import SSDTPE, ProgressState, SSDTPEConfig
from prowam_model.text import load_text_encoder

logger = logging.getLogger(__name__)

PRESETS = ("cpu", "paper")


_AT_LEAST_ONE = ("steps", "batch_size", "window", "restarts", "restart_score_windows", "checkpoint_every", "log_every")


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
    val_fraction: float = 0.2  # held-out episodes (at least one), drawn with seed
    val_episodes: tuple[int, ...] = ()  # explicit held-out episode indices (cross-validation); () = val_fraction
    # Time-warp augmentation (data.py): episode visits replayed at speeds drawn log-uniformly
    # from [low, high] (frames round(k v)), a new speed every speed_segment_steps steps or one
    # per visit (0); (1, 1) = off. Not in the paper: it keeps the encoder from fitting r_t by
    # counting steps.
    speed_range: tuple[float, float] = (1.0, 1.0)
    speed_segment_steps: int = 0  # a new speed every this many steps of a visit; 0 = one speed per visit
    # Memory warm-up: for the first memory_warmup_steps optimizer steps the recurrent state is
    # reset to Z_{-1} at every window, so Z_t must come from the evidence E_t and not from
    # counting steps since the episode began; afterwards it is carried (truncated BPTT). Not in the paper.
    memory_warmup_steps: int = 0
    # Gaussian noise of this std added to the normalised previous actions a_{t-1} of every training
    # frame (data.py), so that Z_t cannot key on the exact arm poses of the training episodes. Not in the paper.
    action_noise_std: float = 0.0
    # One Gaussian offset of this std per episode visit (and action dimension) added to that visit's
    # normalised a_{t-1} (data.py): motion and gripper steps stay, absolute poses stop saying where in
    # the task a visit is. Not in the paper.
    action_offset_std: float = 0.0
    # Restarts: train this many candidates (seeds seed, seed + 1, ..., the split of the first) and keep
    # the one whose final weights give the lowest training objective on the first restart_score_windows
    # windows of the seed-`seed` training stream; 1 = one run. Not in the paper: on the CPU sample the
    # seed decides whether a run reads the gripper command (README, "What stage 1 learns").
    restarts: int = 1
    restart_score_windows: int = 100
    checkpoint_every: int = 100
    log_every: int = 10
    image_key: str = ""  # camera feature; "" = the dataset's first camera
    text_encoder: str = "minilm"  # "minilm", a local HF model folder, or "learned"
    # Speed (meant for GPUs; see the module docstring).
    precision: str = "fp32"  # "fp32" | "bf16" (autocast of the forward) | "fp64" (exactness checks, slow)
    compile: bool = False  # torch.compile the model

    def __post_init__(self) -> None:
        for name in _AT_LEAST_ONE:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)} must be >= 1")
        if self.precision not in training.PRECISIONS:
            raise ValueError(f"precision = {self.precision!r} must be one of {training.PRECISIONS}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction = {self.val_fraction} must be in (0, 1)")
        if len(set(self.val_episodes)) != len(self.val_episodes):
            raise ValueError(f"val_episodes = {list(self.val_episodes)} lists an episode twice")
        low, high = self.speed_range
        if not 0.0 < low <= high:
            raise ValueError(f"speed_range = {list(self.speed_range)}: need 0 < low ({low}) <= high ({high})")
        if self.speed_segment_steps < 0:
            raise ValueError(f"speed_segment_steps = {self.speed_segment_steps} must be >= 0 (0 = one speed per visit)")
        if not self.action_noise_std >= 0.0:  # NaN fails too
            raise ValueError(f"action_noise_std = {self.action_noise_std} must be >= 0")
        if not self.action_offset_std >= 0.0:
            raise ValueError(f"action_offset_std = {self.action_offset_std} must be >= 0")
        if not 0 <= self.memory_warmup_steps <= self.steps:
            raise ValueError(f"memory_warmup_steps = {self.memory_warmup_steps} must be in [0, steps = {self.steps}]")
        if self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps = {self.warmup_steps} must be below steps = {self.steps}")


def load_config(path: Path | None) -> tuple[SSDTPEConfig, TrainConfig]:
    """[model] (``preset = "cpu" | "paper"`` plus any SSDTPEConfig field) and [train] from TOML."""
    if path is None:  # the CPU default, as configs/progress_cpu.toml
        return SSDTPEConfig.cpu_preset(), TrainConfig(
            steps=1200, lr=1e-3, checkpoint_every=200, speed_range=(0.5, 2.0), speed_segment_steps=16
        )
    table = read_toml(Path(path), TrainConfigError, {"model", "train"})
    model_table = dict(table.get("model", {}))
    preset = model_table.pop("preset", "cpu")
    if preset not in PRESETS:
        raise TrainConfigError(f"{path}: [model] preset = {preset!r}; expected one of {PRESETS}")
    base = SSDTPEConfig.cpu_preset() if preset == "cpu" else SSDTPEConfig()
    checked = dataclass_from(SSDTPEConfig, model_table, "model", Path(path), TrainConfigError)
    model_cfg = dataclasses.replace(base, **{k: getattr(checked, k) for k in model_table})
    train_cfg = dataclass_from(TrainConfig, table.get("train", {}), "train", Path(path), TrainConfigError)
    return model_cfg, train_cfg


def window_losses(
    model: nn.Module,
    cfg: SSDTPEConfig,
    win: Window,
    text: TaskText,
    state: ProgressState,
    device: torch.device,
    precision: str = "fp32",
) -> tuple[dict[str, torch.Tensor], ProgressState]:
    """L_sem, L_ord, L_temp and their weighted sum on one window.

    ``model`` is a ProgressModel, possibly inside DDP. Under torch.distributed ``win`` holds
    this rank's rows, the loss values are those of the global batch on every rank, and
    the gradients are this rank's share (``distributed.global_masked_mean``); in one
    process these are the plain masked means.
    """
    b, w = win.valid.shape
    features, tmask = text.batch(win.tasks)
    dtype = torch.float64 if precision == "fp64" else torch.float32  # of the weights, inputs and losses
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        out, state = model(
            win.images.to(device, dtype),
            win.prev_action.to(device, dtype),
            win.is_first.to(device),
            features.to(device, dtype),
            tmask.to(device),
            win.t_norm.to(device, dtype),
            win.prefix_mask.to(device),
            state,
        )
    logits, s_hat, u = out.logits.to(dtype), out.s_hat.to(dtype), out.u.to(dtype)  # losses in fp32 under bf16
    m = logits.shape[-1]
    valid = win.valid.to(device)
    mean = dist.global_masked_mean
    frames = (
        u.reshape(b * w, -1),  # (B*W, Dz)
        win.episode.to(device)[:, None].expand(b, w).reshape(b * w),
        win.t.to(device).reshape(b * w),
        win.r.to(device, dtype).reshape(b * w),
        valid.reshape(b * w),
    )
    keys = TempKeys(*(dist.all_gather_cat(x) for x in frames))  # the global batch's frames, rank order
    parts = {
        "sem": loss_sem(
            logits.reshape(b * w, m),
            win.prefix_target.to(device, dtype).reshape(b * w, m),
            win.prefix_mask.to(device)[:, None, :].expand(b, w, m).reshape(b * w, m),
            valid.reshape(b * w),
            mean=mean,
        ),
        "ord": loss_ord(s_hat, valid[:, 1:] & valid[:, :-1], mean=mean),
        "temp": loss_temp(*frames, cfg.tau_c, cfg.delta_neg, cfg.delta_r, keys=keys, mean=mean),
    }
    parts["total"] = ss_dtpe_loss(parts, cfg)
    return parts, (_fp32_state(state) if precision == "bf16" else state)


def _map_rows(state: ProgressState, fn: Callable[[Tensor], Tensor]) -> ProgressState:
    """``fn`` applied to every per-row (batch-first) tensor of ``state`` (all but Z_{-1})."""
    changes = {}
    for f in dataclasses.fields(state):
        value = getattr(state, f.name)
        if f.name != "z_init" and isinstance(value, Tensor):
            changes[f.name] = fn(value)
    return dataclasses.replace(state, **changes)


def _fp32_state(state: ProgressState) -> ProgressState:
    """bf16 autocast leaves bf16 tensors in the state; carry it in fp32 as fp32 training does."""
    return _map_rows(state, lambda v: v.float() if v.is_floating_point() else v)


def _state_for_checkpoint(state: ProgressState) -> dict[str, Tensor]:
    """The states of all B global rows (gathered from every rank) as named tensors."""
    return state_tensors(_map_rows(state, lambda v: dist.all_gather_cat(v.detach())))


def train_progress(
    dataset: Path,
    run: Path,
    model_cfg: SSDTPEConfig,
    train_cfg: TrainConfig,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
) -> training.TrainResult:
    """Train SS-DTPE on ``dataset`` into ``run``; ``stop_after`` ends early (tests of resume).

    Under torchrun every process calls this; it joins the process group (and leaves it
    at the end) itself. Every rank returns the same training.TrainResult.
    """
    run = Path(run)
    with training.training_run(run, device) as dev:
        if train_cfg.restarts == 1:
            return _train(dataset, run, model_cfg, train_cfg, dev, resume, progress, stop_after)
        return _train_restarts(dataset, run, model_cfg, train_cfg, dev, resume, progress, stop_after)


RESTARTS_DIR = "restarts"


def _train_restarts(
    dataset: Path,
    run: Path,
    model_cfg: SSDTPEConfig,
    train_cfg: TrainConfig,
    dev: torch.device,
    resume: bool,
    progress: bool,
    stop_after: int | None,
) -> training.TrainResult:
    """``train_cfg.restarts`` candidates in ``run/restarts/``, then the best one copied to ``run``.

    ``stop_after`` counts the steps of all candidates in order (a kill during the second
    candidate is ``stop_after`` between ``steps`` and ``2 * steps``).
    """
    if not resume:
        dist.run_on_main(refuse_non_empty, run)
    results: list[training.TrainResult] = []
    val_episodes = train_cfg.val_episodes
    for i in range(train_cfg.restarts):
        budget = None if stop_after is None else max(0, stop_after - i * train_cfg.steps)
        if budget == 0 and i > 0:
            break
        cand_cfg = dataclasses.replace(train_cfg, seed=train_cfg.seed + i, restarts=1, val_episodes=val_episodes)
        cand_run = run / RESTARTS_DIR / f"seed{cand_cfg.seed}"
        logger.info("restart %d of %d: seed %d in %s", i + 1, train_cfg.restarts, cand_cfg.seed, cand_run)
        result = _train(
            dataset, cand_run, model_cfg, cand_cfg, dev, resume, progress, budget, score_seed=train_cfg.seed
        )
        results.append(result)
        val_episodes = tuple(result.val_episodes)  # every candidate holds out the first one's episodes
    if len(results) < train_cfg.restarts or results[-1].steps < train_cfg.steps:  # stopped early
        return dataclasses.replace(results[-1], run=run, steps=sum(r.steps for r in results))
    # every candidate finished, so each has a score (the filter narrows the Optional)
    scores = {train_cfg.seed + i: r.score for i, r in enumerate(results) if r.score is not None}
    kept = min(scores, key=lambda seed: (scores[seed], seed))
    best = results[kept - train_cfg.seed]
    dist.on_main(_keep_restart, run, best.run, scores, kept, train_cfg)
    dist.barrier()
    logger.info("kept restart seed %d of %s (restart scores %s)", kept, sorted(scores), scores)
    return dataclasses.replace(best, run=run, restart_scores=scores, kept_seed=kept)


def _keep_restart(run: Path, chosen: Path, scores: dict[int, float], kept: int, train_cfg: TrainConfig) -> None:
    """Rank 0: copy the kept candidate's files into ``run`` (replacing an earlier pick) and write restarts.json."""
    for name in ("config.json", "split.json", "log.jsonl"):
        shutil.copyfile(chosen / name, run / f"{name}.tmp")
        (run / f"{name}.tmp").replace(run / name)
    tmp = run / "checkpoints.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(chosen / "checkpoints", tmp, symlinks=True)  # `last` stays a relative link
    if (run / "checkpoints").exists():
        shutil.rmtree(run / "checkpoints")
    tmp.rename(run / "checkpoints")
    record = {
        "restarts": train_cfg.restarts,
        "score": f"training objective (total loss) of the final weights, mean over the first "
        f"{train_cfg.restart_score_windows} windows of the seed-{train_cfg.seed} training stream",
        "candidates": [
            {"seed": seed, "run": f"{RESTARTS_DIR}/seed{seed}", "score": score}
            for seed, score in sorted(scores.items())
        ],
        "kept_seed": kept,
    }
    (run / "restarts.json").write_text(json.dumps(record, indent=2) + "\n")


def training_stream(episodes: list[EpisodeData], train_cfg: TrainConfig, rows: range | None = None) -> WindowStream:
    """The windows a run with ``train_cfg`` trains on (``rows``: this process's shard of the batch rows)."""
    return WindowStream(
        episodes,
        train_cfg.batch_size,
        train_cfg.window,
        train_cfg.seed,
        rows=rows,
        speed_range=train_cfg.speed_range,
        speed_segment_steps=train_cfg.speed_segment_steps,
        action_noise_std=train_cfg.action_noise_std,
        action_offset_std=train_cfg.action_offset_std,
    )


def window_start_state(encoder: SSDTPE, state: ProgressState, step: int, train_cfg: TrainConfig) -> ProgressState:
    """The state training step ``step`` starts from: ``state``, carried from the previous window,
    or Z_{-1} for every row while ``step < train_cfg.memory_warmup_steps``."""
    if step < train_cfg.memory_warmup_steps:
        return encoder.initial_state(state.z.shape[0], state.z.device)
    return state


def _train(
    dataset: Path,
    run: Path,
    model_cfg: SSDTPEConfig,
    train_cfg: TrainConfig,
    dev: torch.device,
    resume: bool,
    progress: bool,
    stop_after: int | None,
    score_seed: int | None = None,
) -> training.TrainResult:
    """One run; with ``score_seed``, a finished run also gets its restart score (``restart_score``)."""
    from lerobot.utils.random_utils import set_seed  # lazy: LeRobot's utils import its package (start-up)

    rows = dist.shard_rows(train_cfg.batch_size)  # this rank's rows of the global batch
    set_seed(train_cfg.seed)
    episodes = load_episodes(dataset, train_cfg.image_key or None, tuple(model_cfg.image_size))
    text_encoder = load_text_encoder(train_cfg.text_encoder)
    if not text_encoder.learned:
        model_cfg = dataclasses.replace(model_cfg, text_dim=text_encoder.dim)
    train_ids, val_ids = split_episodes(
        [e.episode_index for e in episodes], train_cfg.val_fraction, train_cfg.seed, train_cfg.val_episodes, dataset
    )
    train_eps = [e for e in episodes if e.episode_index in train_ids]
    text = task_text(text_encoder, episodes, dataset)
    stream = training_stream(train_eps, train_cfg, rows)
    model_cfg = dataclasses.replace(model_cfg, mean_episode_length=stream.mean_length)
    action_dim = episodes[0].prev_action.shape[1]
    raw = ProgressModel(model_cfg, action_dim, text.vocab_size).to(dev, training.dtype_of(train_cfg.precision))
    opt = torch.optim.AdamW(raw.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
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
    sched = torch.optim.lr_scheduler.LambdaLR(opt, training.cosine_schedule(train_cfg.warmup_steps, train_cfg.steps))
    state = raw.encoder.initial_state(len(rows), dev)
    start = 0
    ckpt = dist.run_on_main(_prepare_run, run, resume, config, train_cfg)  # every rank resumes from this one
    if ckpt is not None:
        start, extra = training.resume_from(ckpt, raw, opt, sched)
        state = _map_rows(state_from_tensors(state, extra), lambda v: v[rows.start : rows.stop].contiguous())
        logger.info("resumed %s at step %d", run, start)
    if train_cfg.compile:
        raw.compile()  # in place: parameter names (checkpoints) unchanged
    # static: heads of switched-off objectives stay unused; nothing to synchronise when no objective trains
    model = dist.wrap_ddp(raw, dev, static_graph=True) if model_cfg.trains else raw
    scale = dist.grad_scale()  # DDP averages over ranks; the shares must be summed

    def step_fn(step: int) -> tuple[dict[str, Tensor], Tensor]:
        nonlocal state
        state = window_start_state(raw.encoder, state, step, train_cfg)
        parts, state = window_losses(model, model_cfg, stream.at(step), text, state, dev, train_cfg.precision)
        opt.zero_grad(set_to_none=True)
        if model_cfg.trains:
            (parts["total"] * scale).backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(raw.parameters(), train_cfg.grad_clip)
            opt.step()
        else:  # every objective off: the encoder keeps its (seeded) initialisation, as the ablation means
            grad_norm = torch.zeros(())
        sched.step()
        state = state.detach()
        return parts, grad_norm

    def save_fn(steps_done: int) -> None:
        extra = _state_for_checkpoint(state)  # a collective: every rank takes part
        dist.on_main(save_checkpoint, run, steps_done, raw, config, opt, extra, {"lr": sched.get_last_lr()[0]})

    end = train_cfg.steps if stop_after is None else min(train_cfg.steps, stop_after)
    model.train()
    losses, loop_s = training.train_loop(
        run=run, start=start, end=end, total=train_cfg.steps, step_fn=step_fn, save_fn=save_fn, sched=sched,
        log_every=train_cfg.log_every, checkpoint_every=train_cfg.checkpoint_every, desc="Training SS-DTPE",
        postfix={"loss": "total", "sem": "sem", "temp": "temp"}, progress=progress,
    )  # fmt: skip
    score = None
    if score_seed is not None and end == train_cfg.steps:
        score_stream = training_stream(train_eps, dataclasses.replace(train_cfg, seed=score_seed), rows)
        windows = train_cfg.restart_score_windows
        score = restart_score(raw, model_cfg, score_stream, text, windows, dev, train_cfg.precision)
    dist.barrier()  # rank 0's last checkpoint is written before any rank returns
    return training.TrainResult(run, end, losses, train_ids, val_ids, loop_s, score)


def _prepare_run(run: Path, resume: bool, config: dict[str, Any], train_cfg: TrainConfig) -> Path | None:
    """Rank 0: ``training.prepare_run`` plus the run's ``split.json``."""
    ckpt = training.prepare_run(run, resume, config)
    write_split(run / "split.json", config["train_episodes"], config["val_episodes"], train_cfg.seed)
    return ckpt


@torch.no_grad()
def restart_score(
    model: ProgressModel,
    cfg: SSDTPEConfig,
    stream: WindowStream,
    text: TaskText,
    windows: int,
    device: torch.device,
    precision: str = "fp32",
) -> float:
    """Mean training objective (total loss) of ``model`` over the first ``windows`` windows of ``stream``,
    the recurrent state carried from window to window as in training (no gradient, no memory warm-up)."""
    was_training = model.training
    model.eval()
    state = model.encoder.initial_state(len(stream.rows), device)
    total = 0.0
    for step in range(windows):
        parts, state = window_losses(model, cfg, stream.at(step), text, state, device, precision)
        total += float(parts["total"])
    model.train(was_training)
    return total / windows
