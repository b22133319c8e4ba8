"""ProWAM as a LeRobot policy: the same ``ProWAM`` (frozen SS-DTPE + joint WAM with HPIM) and loss as
``prowam train --stage wam``, fed by LeRobot's dataloader and processors.

::

    LeRobot batch (after the preprocessor: state and action normalised with meta/stats.json)
      observation.images.<cam>  (B, 1 + N_f, 3, H, W)  O_t and its futures (delta_timestamps)
      observation.state         (B, 1 + N_f, D_s)      row 0 is s_t
      action, action_is_pad     (B, H_a, A), (B, H_a)  a_t .. a_{t+H_a-1}
      index, task               (B,), [B]              -> Z_t, Z_{t-1}, a_{t-1}, y^d from the frame cache
                      |
                  WAMBatch  --> ProWAM.wam(batch) -> L_act + lambda_vid L_vid + lambda_gate L_gate

Z_t must be the frozen SS-DTPE run over the whole episode from t = 0, which a random-access
dataloader cannot do, so the policy runs it once per episode of the training dataset (the
same ``prepare`` as stage 2) at its first ``forward`` and looks the frames up by the batch's
global ``index`` (LeRobot's preprocessor keeps ``index``, ``episode_index`` and ``task`` but
drops other non-observation columns such as ``frame_index`` and ``prowam.gate_*``; when the
batch still holds ``prowam.gate_target``/``prowam.gate_valid`` those are used). The dataset is
the root of the ``dataset_meta`` that ``make_policy`` passes in (``lerobot-train``'s
``--dataset.root``), recorded as ``config.dataset_root``; a policy built without dataset
metadata uses ``config.dataset_root``.

Online (``select_action``, ``lerobot-eval``): as ``prowam_model.policy.ProWAMPolicy``. ``reset()``
puts SS-DTPE back to Z_{-1} and the start-action token; every call advances SS-DTPE by one tick
with the observation and the previously returned action; every ``n_action_steps`` calls the WAM
samples a new chunk on the fresh Z_t.
"""

from __future__ import annotations

import contextvars
import copy
import dataclasses
import logging
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from lerobot_policy_prowam.configuration_prowam import ProWAMConfig
from prowam_data.constants import ACTION, GATE_TARGET, GATE_VALID, OBS_STATE
from prowam_data.dataset import Dataset
from prowam_model.progress.model import ProgressModel, TaskText, build_progress_model, load_progress_run
from prowam_model.text import text_encoder_for
from prowam_model.wam.data import prepare, wam_frames
from prowam_model.wam.joint_wam import WAMBatch
from prowam_model.wam.latents import ConvAutoencoder, train_autoencoder
from prowam_model.wam.model import ProWAM, build_wam

logger = logging.getLogger(__name__)

# True while ``from_pretrained`` builds the policy: the frozen SS-DTPE is then built from
# ``config.progress_config`` and gets its weights from the checkpoint, not from the stage-1 run.
_LOADING_CHECKPOINT: contextvars.ContextVar[bool] = contextvars.ContextVar("prowam_loading", default=False)


@contextmanager
def loading_checkpoint() -> Iterator[None]:
    token = _LOADING_CHECKPOINT.set(True)
    try:
        yield
    finally:
        _LOADING_CHECKPOINT.reset(token)


def build_prowam_model(config: ProWAMConfig, progress: ProgressModel) -> ProWAM:
    """``ProWAM(progress, wam)`` with the backbone ``config.backbone`` (features already set)."""
    action_dim = int(config.action_feature.shape[0])
    state = config.robot_state_feature
    state_dim = int(state.shape[0]) if state is not None else 1
    if progress.encoder.action_dim != action_dim:
        raise ValueError(
            f"the SS-DTPE of {config.progress_checkpoint} reads {progress.encoder.action_dim} action dims, "
            f"the dataset's action has {action_dim}"
        )
    fastwam = dataclasses.replace(config.fastwam, device=str(config.device)) if config.backbone == "fastwam" else None
    return build_wam(config.wam, progress, action_dim, state_dim, fastwam)


@dataclass
class FrameCache:
    """Per dataset frame (rows in episode order): Z_t, Z_{t-1}, a_{t-1}, t and the gate labels."""

    z: Tensor  # (N, P, D_p)
    z_prev: Tensor  # (N, P, D_p)
    prev_action: Tensor  # (N, A) normalised a_{t-1}, zeros at t = 0
    t: Tensor  # (N,) long, frame index in its episode
    gate_target: Tensor  # (N,)
    gate_valid: Tensor  # bool (N,)
    row_of_index: Tensor  # (max global index + 1,) long, -1 where the dataset has no such frame
    episode_start: dict[int, int]  # episode_index -> its first row
    text: TaskText
    root: Path

    def rows(self, batch: dict[str, Any]) -> Tensor:
        if "index" in batch:
            index = torch.as_tensor(batch["index"]).reshape(-1).long().cpu()
            inside = (index >= 0) & (index < len(self.row_of_index))
            rows = torch.full_like(index, -1)
            rows[inside] = self.row_of_index[index[inside]]
        elif "episode_index" in batch and "frame_index" in batch:
            ep = torch.as_tensor(batch["episode_index"]).reshape(-1).tolist()
            t = torch.as_tensor(batch["frame_index"]).reshape(-1).long()
            rows = torch.tensor([self.episode_start.get(int(e), -(10**12)) for e in ep]) + t
        else:
            raise ValueError("a prowam training batch needs 'index' (or 'episode_index' and 'frame_index')")
        if (rows < 0).any():
            bad = torch.as_tensor(batch.get("index", batch.get("frame_index")))[rows < 0][:3].tolist()
            raise ValueError(f"frames {bad} of the batch are not in {self.root} (the dataset Z_t were computed on)")
        return rows


def quantise_resize(frames: Tensor, size: tuple[int, int]) -> Tensor:
    """Float frames (..., 3, H, W) in [0, 1] -> the 8-bit frames resized as ``prowam_model.data.load_episodes``
    does (antialiased bilinear, rounded), back in [0, 1]."""
    lead = frames.shape[:-3]
    x = (frames.reshape(-1, *frames.shape[-3:]).float().clamp(0, 1) * 255.0).round()  # (N, 3, H, W)
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False).round().clamp(0, 255)
    return (x / 255.0).reshape(*lead, 3, *size)


class ProWAMPolicy(PreTrainedPolicy):
    """ProWAM for ``lerobot-train``/``lerobot-eval`` (``--policy.type=prowam``)."""

    config_class = ProWAMConfig
    name = "prowam"

    def __init__(
        self,
        config: ProWAMConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        self.config: ProWAMConfig = config
        progress = self._progress(config)
        if config.image_key is None:
            stage1_key = config.progress_config.get("image_key")
            config.image_key = stage1_key if stage1_key in config.image_features else config.camera_key
        if dataset_meta is not None:  # training (or fine-tuning) on this dataset: Z_t are computed on it
            config.dataset_root = str(Path(dataset_meta.root).resolve())
            if not _LOADING_CHECKPOINT.get():
                lengths = [int(n) for n in dataset_meta.episodes["length"]]
                config.wam.mean_episode_length = float(np.mean(lengths))  # t_norm of the time-only source
        self.model = build_prowam_model(config, progress)
        self._cache: FrameCache | None = None
        self._text_encoder: Any = None
        self._text_features: dict[str, Tensor] = {}
        self.reset()

    @classmethod
    def from_pretrained(cls, *args: Any, **kwargs: Any) -> ProWAMPolicy:  # type: ignore[override]
        """LeRobot's loader; the frozen SS-DTPE comes from the checkpoint's weights and config."""
        with loading_checkpoint():
            return super().from_pretrained(*args, **kwargs)

    @staticmethod
    def _progress(config: ProWAMConfig) -> ProgressModel:
        if _LOADING_CHECKPOINT.get():
            if config.progress_config is None:
                raise ValueError("a prowam checkpoint's config.json lacks progress_config (the stage-1 config)")
            return build_progress_model(config.progress_config)  # weights follow from model.safetensors
        if not config.progress_checkpoint:
            raise ValueError(
                "policy.progress_checkpoint is required: the SS-DTPE stage-1 run "
                "(prowam train DIR --stage progress --out RUN1)"
            )
        p_config, progress, ckpt = load_progress_run(config.progress_checkpoint)
        config.progress_config = p_config
        config.progress_checkpoint = str(Path(ckpt).resolve())
        return progress

    # -- LeRobot's interface ----------------------------------------------------------------

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.model.wam.parameters() if p.requires_grad]  # the SS-DTPE stays frozen

    def reset(self) -> None:
        """A new episode: SS-DTPE memory back to Z_{-1}, start-action token next, empty chunk, noise reseeded."""
        self._state: Any = None  # ProgressState, made for the batch size of the first call
        self._z_prev: Tensor | None = None
        self._prev_action: Tensor | None = None
        self._t = 0
        self._queue: deque[Tensor] = deque()
        self._generator: torch.Generator | None = None
        self.last_gate: Tensor | None = None

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict[str, Any]]:
        """L_act + lambda_vid L_vid + lambda_gate L_gate of one LeRobot batch (the stage-2 loss)."""
        if reduction != "mean":
            raise ValueError(f"policy 'prowam' computes batch-mean losses only, got reduction={reduction!r}")
        out = self.model.wam(self.training_batch(batch))
        info = {k: float(v.detach()) for k, v in out.parts.items()}
        info["gate_mean"] = float(out.gate.detach().mean())
        return out.loss, info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """One control tick (SS-DTPE advanced with this observation) and a fresh chunk (B, H_a, A), normalised."""
        self.eval()
        wb = self._tick(batch)
        actions, _, d = self.model.wam.sample(wb, generator=self._noise(wb.image.device))
        self.last_gate = d
        return actions

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """The action (B, A) to execute now, normalised (the postprocessor unnormalises it)."""
        self.eval()
        wb = self._tick(batch)
        if not self._queue:
            actions, _, d = self.model.wam.sample(wb, generator=self._noise(wb.image.device))
            self.last_gate = d
            self._queue.extend(actions[:, : self.config.n_action_steps].transpose(0, 1))  # n x (B, A)
        action = self._queue.popleft()
        self._prev_action = action  # a_{t-1} of the next tick (SS-DTPE reads normalised actions)
        return action

    # -- training batches ----------------------------------------------------------------------

    @property
    def wam_image_size(self) -> tuple[int, int]:
        size = self.config.fastwam.image_size if self.config.backbone == "fastwam" else self.config.wam.image_size
        return (int(size[0]), int(size[1]))

    def frame_cache(self) -> FrameCache:
        """Z_t of every frame of the training dataset (built once, by the frozen SS-DTPE from t = 0)."""
        if self._cache is None:
            self._cache = self._build_cache()
        return self._cache

    def _build_cache(self) -> FrameCache:
        if self.config.dataset_root is None:
            raise ValueError(
                "policy 'prowam' needs the training dataset to compute Z_t: set --policy.dataset_root "
                "or build the policy with make_policy(cfg, ds_meta=...)"
            )
        root = Path(self.config.dataset_root)
        progress = copy.deepcopy(self.model.progress).cpu()  # prepare runs the SS-DTPE on the CPU
        p_config = {**self.config.progress_config, "image_key": self.config.image_key}
        logger.info("prowam: running the frozen SS-DTPE over every episode of %s (once)", root)
        data, text = prepare(root, p_config, progress)
        self._fit_latents(root, data, [int(i) for i in self.config.progress_config["train_episodes"]])
        table = Dataset(root).lerobot().hf_dataset.with_format(None)
        ep_col = np.asarray(table["episode_index"])
        index_col = np.asarray(table["index"])
        row_of_index = torch.full((int(index_col.max()) + 1,), -1, dtype=torch.long)
        start, episode_start, t = 0, {}, []
        for ep in data.episodes:
            idx = index_col[ep_col == ep.base.episode_index]
            row_of_index[torch.from_numpy(idx.astype(np.int64))] = torch.arange(start, start + ep.length)
            episode_start[ep.base.episode_index] = start
            t.append(torch.arange(ep.length))
            start += ep.length
        eps = data.episodes
        return FrameCache(
            z=torch.cat([e.z for e in eps]),
            z_prev=torch.cat([e.z_prev for e in eps]),
            prev_action=torch.cat([e.base.prev_action for e in eps]),
            t=torch.cat(t),
            gate_target=torch.cat([e.gate_target for e in eps]),
            gate_valid=torch.cat([e.gate_valid for e in eps]),
            row_of_index=row_of_index,
            episode_start=episode_start,
            text=text,
            root=root,
        )

    def _fit_latents(self, root: Path, data: Any, train_ids: list[int]) -> None:
        """wam.latent = "autoencoder": fit the frozen autoencoder once, on the stage-1 run's training episodes
        (a checkpoint already holds a fitted one)."""
        wam = self.model.wam
        latents = getattr(wam, "latents", None)
        if not isinstance(latents, ConvAutoencoder) or bool(latents.fitted):
            return
        episodes = [e for e in data.episodes if e.base.episode_index in train_ids]
        if not episodes:  # another dataset than stage 1's: its split says nothing here
            logger.warning("prowam: no stage-1 training episode in %s; fitting the autoencoder on all", root)
            episodes = data.episodes
        frames = wam_frames(root, episodes, data.image_key, wam.cfg.image_size)
        logger.info("prowam: fitting the autoencoder latent on %d training episodes of %s", len(frames), root)
        device = latents.latent_mean.device
        ae, _ = train_autoencoder(torch.cat(list(frames.values())), wam.cfg.autoencoder, wam.cfg.image_size)
        latents.load_state_dict(ae.state_dict())
        latents.to(device)

    def training_batch(self, batch: dict[str, Any]) -> WAMBatch:
        """The ``WAMBatch`` of a LeRobot batch (what ``wam_data.collate`` builds for ``prowam train``)."""
        cache = self.frame_cache()
        key, cfg = self.config.image_key, self.config.wam
        frames = batch[key]
        if frames.ndim == 4:
            raise ValueError(f"batch[{key!r}] has no time axis: the dataset was not opened with the policy's "
                             "delta_timestamps (observation_delta_indices)")  # fmt: skip
        device = frames.device
        frames = quantise_resize(frames, self.wam_image_size)  # (B, 1 + N_f, 3, H, W)
        b = frames.shape[0]
        pad = batch.get(f"{key}_is_pad")
        future_valid = ~pad[:, 1:].bool() if pad is not None else torch.ones(b, frames.shape[1] - 1, dtype=torch.bool)
        rows = cache.rows(batch)
        actions = batch[ACTION]
        action_pad = batch.get(f"{ACTION}_is_pad")
        action_valid = ~action_pad.bool() if action_pad is not None else torch.ones(actions.shape[:2], dtype=torch.bool)
        if GATE_TARGET in batch and GATE_VALID in batch:
            gate_target = torch.as_tensor(batch[GATE_TARGET]).reshape(b, -1)[:, 0].float()
            gate_valid = torch.as_tensor(batch[GATE_VALID]).reshape(b, -1)[:, 0] > 0.5
        else:
            gate_target, gate_valid = cache.gate_target[rows], cache.gate_valid[rows]
        tokens, tmask = self._text(list(batch["task"]), cache.text)
        return WAMBatch(
            image=frames[:, 0],
            future_images=frames[:, 1:],
            future_valid=future_valid,
            state=self._state_of(batch, b, device),
            text=tokens,
            text_mask=tmask,
            z=cache.z[rows],
            z_prev=cache.z_prev[rows],
            prev_action=cache.prev_action[rows],
            t_norm=cache.t[rows].float() / cfg.mean_episode_length,
            actions=actions.float(),
            action_valid=action_valid,
            gate_target=gate_target,
            gate_valid=gate_valid,
        ).to(device)

    def _state_of(self, batch: dict[str, Any], b: int, device: torch.device) -> Tensor:
        if OBS_STATE not in batch:
            if self.config.wam.use_state:
                raise ValueError(f"the batch has no {OBS_STATE!r} (wam.use_state is on)")
            return torch.zeros(b, 1, device=device)
        state = batch[OBS_STATE].float()
        return state[:, 0] if state.ndim == 3 else state  # (B, D_s): s_t

    def _text(self, tasks: list[str], known: TaskText | None = None) -> tuple[Tensor, Tensor]:
        """Token features c_i (B, M, D_t) and mask of the instructions, through SS-DTPE's text table."""
        progress = self.model.progress
        device = next(progress.parameters()).device
        if known is not None and all(t in known.features for t in tasks):
            feats, mask = known.batch(tasks)  # the stage-2 trainer's padded features
        else:
            if self._text_encoder is None:
                self._text_encoder = text_encoder_for(self.config.progress_config)
            for task in tasks:
                if task not in self._text_features:
                    self._text_features[task] = self._text_encoder.encode(task).features
            per = [self._text_features[t] for t in tasks]
            width = max(f.shape[0] for f in per)
            feats = torch.zeros(len(per), width, per[0].shape[1], dtype=per[0].dtype)
            mask = torch.zeros(len(per), width, dtype=torch.bool)
            for i, f in enumerate(per):
                feats[i, : f.shape[0]], mask[i, : f.shape[0]] = f, True
        with torch.no_grad():
            return progress.text(feats.to(device)), mask.to(device)

    # -- online -------------------------------------------------------------------------------

    def _noise(self, device: torch.device) -> torch.Generator:
        if self._generator is None:
            self._generator = torch.Generator(device=device).manual_seed(self.config.inference_seed)
        return self._generator

    def _tick(self, batch: dict[str, Any]) -> WAMBatch:
        """Advance SS-DTPE by one control tick; the ``WAMBatch`` of this observation (no targets)."""
        enc = self.model.progress.encoder
        key = self.config.image_key
        if key not in batch:
            raise ValueError(f"the observation has no {key!r} (keys: {', '.join(sorted(batch))})")
        if "task" not in batch:
            raise ValueError("the observation has no 'task' (the instruction); lerobot-eval adds the env's task")
        frame = batch[key]
        frame = frame[:, 0] if frame.ndim == 5 else frame  # (B, 3, H, W)
        if frame.ndim != 4 or frame.shape[1] != 3:
            raise ValueError(f"observation[{key!r}] must be (B, 3, H, W) in [0, 1], got {tuple(frame.shape)}")
        device, b = frame.device, frame.shape[0]
        tasks = [batch["task"]] * b if isinstance(batch["task"], str) else list(batch["task"])
        text, tmask = self._text(tasks)
        text, tmask = text.to(device), tmask.to(device)
        if self._state is None:
            self._state = enc.initial_state(b, device)
            self._z_prev = enc.z_init.detach()[None].expand(b, -1, -1).to(device)  # Z_{-1}
            self._prev_action = torch.zeros(b, enc.action_dim, device=device)
        is_first = torch.full((b,), self._t == 0, dtype=torch.bool, device=device)
        t_norm = enc.cfg.normalise_time(torch.full((b,), self._t, device=device))
        progress_image = quantise_resize(frame, tuple(enc.cfg.image_size))
        z, self._state = enc.step(progress_image, self._prev_action, is_first, text, tmask, t_norm, self._state)
        cfg = self.config.wam
        n_future = self.config.video_frames - 1
        image = quantise_resize(frame, self.wam_image_size)
        wb = WAMBatch(
            image=image,
            future_images=torch.zeros(b, n_future, *image.shape[1:], device=device),
            future_valid=torch.zeros(b, n_future, dtype=torch.bool, device=device),
            state=self._state_of(batch, b, device),
            text=text,
            text_mask=tmask,
            z=z,
            z_prev=self._z_prev,
            prev_action=self._prev_action,
            t_norm=torch.full((b,), self._t / cfg.mean_episode_length, device=device),
            actions=torch.zeros(b, cfg.action_horizon, enc.action_dim, device=device),
            action_valid=torch.zeros(b, cfg.action_horizon, dtype=torch.bool, device=device),
            gate_target=torch.zeros(b, device=device),
            gate_valid=torch.zeros(b, dtype=torch.bool, device=device),
        )
        self._z_prev = z
        self._t += 1
        return wb
