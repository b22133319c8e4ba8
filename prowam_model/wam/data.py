"""Stage-2 data: frames of a labeled LeRobot dataset with their chunks, futures, gate labels and Z_t.

Each training row is one frame t of one episode: O_t, the future frames t + k * stride
(k = 1..N_f), the action chunk a_t..a_{t+H_a-1}, the state, the instruction's token
features, the gate label y^d with its validity, and the frozen SS-DTPE's Z_t and Z_{t-1}
(computed once per episode from t = 0, exactly as online, and cached). Chunks and futures
that run past an episode's end are padded with its last frame/action and masked out of the
losses. State and action are normalised with the dataset's ``meta/stats.json``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from prowam_data.constants import ACTION, ANCHOR_GRIPPER, EE_POS, GATE_TARGET, GATE_VALID, OBS_STATE
from prowam_data.dataset import Dataset
from prowam_data.kinematics.robots import KinematicsError
from prowam_model.episodes import DataError, EpisodeData, load_episodes
from prowam_model.progress.model import ProgressModel, TaskText, task_text
from prowam_model.text import text_encoder_for
from prowam_model.wam.anchors import anchor_targets, gripper_phases
from prowam_model.wam.ee_actions import GRIPPER_COLUMN, EEActionSpace
from prowam_model.wam.joint_wam import JointWAM, WAMBatch, WAMConfig

logger = logging.getLogger(__name__)


@dataclass
class Normalizer:
    """Mean/std normalisation of one feature (std floored at 1e-6), from ``meta/stats.json``."""

    mean: np.ndarray
    std: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, dtype=np.float32) - self.mean) / self.std).astype(np.float32)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=np.float32) * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> Normalizer:
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))

    @classmethod
    def from_stats(cls, stats: dict[str, object]) -> Normalizer:
        mean = np.asarray(stats["mean"], dtype=np.float32).reshape(-1)
        std = np.maximum(np.asarray(stats["std"], dtype=np.float32).reshape(-1), 1e-6)
        return cls(mean, std)


@dataclass
class WAMEpisode:
    base: EpisodeData  # images, normalised a_{t-1}, task, ...
    state: torch.Tensor  # (T, D_s) normalised
    action: torch.Tensor  # (T, A) normalised a_t
    gate_target: torch.Tensor  # (T,) y^d
    gate_valid: torch.Tensor  # bool (T,)
    z: torch.Tensor  # (T, P, D_p) Z_t of the frozen SS-DTPE
    z_prev: torch.Tensor  # (T, P, D_p) Z_{t-1}; row 0 is Z_{-1}
    latents: torch.Tensor | None = None  # (T, S, C) the WAM's frozen latents of every frame (attach_latents)
    anchor_uv: torch.Tensor | None = None  # (T, K, 2) wam.anchors targets (attach_anchors)
    anchor_valid: torch.Tensor | None = None  # bool (T, K)
    anchor_pos: np.ndarray | None = None  # (K, 3) world positions of the episode's anchors (NaN: none)
    anchor_phase: torch.Tensor | None = None  # (T,) long, wam.anchor_frame: gripper-command crossings before t

    @property
    def length(self) -> int:
        return self.base.length


@dataclass
class WAMDataset:
    episodes: list[WAMEpisode]
    state_norm: Normalizer
    action_norm: Normalizer  # of the WAM's actions (end-effector targets with action_space = "ee")
    image_key: str
    ee: EEActionSpace | None = None  # action_space = "ee": the joint <-> end-effector mapping
    joint_action_norm: Normalizer | None = None  # action_space = "ee": the dataset's action stats (a_{t-1})


def _column(table: object, key: str) -> np.ndarray:
    values = np.asarray(table[key], dtype=np.float32)  # type: ignore[index]
    return values.reshape(len(values), -1)


@torch.no_grad()
def progress_tokens(progress: ProgressModel, ep: EpisodeData, text: TaskText) -> tuple[torch.Tensor, torch.Tensor]:
    """Z_t and Z_{t-1} (T, P, D) of one episode, the frozen SS-DTPE run from t = 0 one tick at a time."""
    enc = progress.encoder
    tokens, tmask = text.batch([ep.task])
    tokens = progress.text(tokens)
    state = enc.initial_state(1, torch.device("cpu"))
    t = torch.arange(ep.length)
    z, _ = enc(
        ep.images[None].float() / 255.0,
        ep.prev_action[None],
        (t == 0)[None],
        tokens,
        tmask,
        enc.cfg.normalise_time(t[None]),
        state,
    )  # (1, T, P, D)
    z = z[0]
    z_prev = torch.cat([enc.z_init.detach()[None], z[:-1]], dim=0)  # Z_{-1} at t = 0
    return z, z_prev


def ee_action_space(dataset: Dataset) -> EEActionSpace:
    """The joint <-> end-effector mapping of ``dataset``: the robot of its ``label-gates`` run, its action and
    state names."""
    arms = (dataset.meta.prowam.get("label_gates") or {}).get("arms") or []
    if not arms:
        raise DataError(f"{dataset.root}: action_space = 'ee' needs the robot of `prowam label-gates` (none recorded)")
    arm = arms[0]
    try:
        return EEActionSpace.from_dict(
            {"robot": arm["robot"], "urdf": arm.get("urdf", ""), "ee_frame": arm["ee_frame"],
             "action_names": dataset.meta.names(ACTION), "state_names": dataset.meta.names(OBS_STATE)}
        )  # fmt: skip
    except (KinematicsError, KeyError, TypeError) as err:
        raise DataError(f"{dataset.root}: action_space = 'ee': {err}") from err


def load_wam_dataset(
    root: Path | Dataset,
    episodes: list[EpisodeData],
    image_key: str | None,
    progress: ProgressModel,
    text: TaskText,
    action_space: str = "joint",
) -> WAMDataset:
    """``episodes`` (from ``episodes.load_episodes(root, ...)``) with the columns stage 2 needs and their cached
    Z_t; ``root`` is a dataset folder or a ``Dataset`` already open. ``action_space = "ee"``: actions as
    end-effector targets and the state with the end effector's position appended (``wam.ee_actions``)."""
    dataset = root if isinstance(root, Dataset) else Dataset(root)
    root = dataset.root
    ds = dataset.lerobot()
    features = ds.meta.features
    missing = [k for k in (GATE_TARGET, GATE_VALID, OBS_STATE) if k not in features]
    if missing:
        hint = " (run `prowam label-gates` first)" if GATE_TARGET in missing else ""
        raise DataError(f"{root}: no {', '.join(missing)} feature{hint}")
    cams = [k for k in ds.meta.video_keys if k.startswith("observation.images.")]
    key = image_key or cams[0]
    table = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(table["episode_index"])
    state_norm = Normalizer.from_stats(ds.meta.stats[OBS_STATE])
    action_norm = Normalizer.from_stats(ds.meta.stats[ACTION])
    ee, joint_norm = None, None
    if action_space == "ee":
        ee, joint_norm = ee_action_space(dataset), action_norm
        raw_state = np.concatenate([_column(table, OBS_STATE), ee.ee_position(_column(table, OBS_STATE))], axis=1)
        raw_action = ee.to_ee(_column(table, ACTION))
        state_norm = Normalizer(raw_state.mean(0), np.maximum(raw_state.std(0), 1e-6))
        action_norm = Normalizer(raw_action.mean(0), np.maximum(raw_action.std(0), 1e-6))
        state, action = state_norm(raw_state), action_norm(raw_action)
    else:
        state = state_norm(_column(table, OBS_STATE))
        action = action_norm(_column(table, ACTION))
    gate_t = _column(table, GATE_TARGET)[:, 0]
    gate_v = _column(table, GATE_VALID)[:, 0] > 0.5
    for name, values in ((OBS_STATE, state), (ACTION, action), (GATE_TARGET, gate_t)):
        if not np.isfinite(values).all():
            raise DataError(f"{root}: {name} holds NaN or inf values")
    out = []
    for ep in episodes:
        rows = np.flatnonzero(ep_col == ep.episode_index)
        z, z_prev = progress_tokens(progress, ep, text)
        out.append(
            WAMEpisode(
                base=ep,
                state=torch.from_numpy(state[rows]),
                action=torch.from_numpy(action[rows]),
                gate_target=torch.from_numpy(gate_t[rows]),
                gate_valid=torch.from_numpy(gate_v[rows]),
                z=z,
                z_prev=z_prev,
            )
        )
    return WAMDataset(out, state_norm, action_norm, key, ee, joint_norm)


def collate(
    episodes: list[WAMEpisode],
    rows: list[tuple[int, int]],
    cfg: WAMConfig,
    text: TaskText,
    progress: ProgressModel,
    mean_length: float,
) -> WAMBatch:
    """A WAMBatch of the frames ``rows`` = [(episode position, t), ...]."""
    b, h, nf = len(rows), cfg.action_horizon, cfg.future_frames
    first = episodes[rows[0][0]]
    img_shape = first.base.images.shape[1:]
    image = torch.zeros(b, *img_shape, dtype=torch.uint8)
    future = torch.zeros(b, nf, *img_shape, dtype=torch.uint8)
    future_valid = torch.zeros(b, nf, dtype=torch.bool)
    actions = torch.zeros(b, h, first.action.shape[1])
    action_valid = torch.zeros(b, h, dtype=torch.bool)
    state = torch.zeros(b, first.state.shape[1])
    prev = torch.zeros(b, first.base.prev_action.shape[1])  # a_{t-1} in the dataset's own (joint) units
    z = torch.zeros(b, *first.z.shape[1:])
    z_prev = torch.zeros_like(z)
    t_norm = torch.zeros(b)
    gate_t = torch.zeros(b)
    gate_v = torch.zeros(b, dtype=torch.bool)
    cached = all(episodes[e].latents is not None for e, _ in rows)
    latents = torch.zeros(b, 1 + nf, *first.latents.shape[1:]) if cached and first.latents is not None else None
    anchored = cfg.anchors > 0 and all(episodes[e].anchor_uv is not None for e, _ in rows)
    anchor_uv = torch.zeros(b, cfg.anchors, 2) if anchored else None
    anchor_valid = torch.zeros(b, cfg.anchors, dtype=torch.bool) if anchored else None
    phased = cfg.anchor_frame and all(episodes[e].anchor_phase is not None for e, _ in rows)
    anchor_phase = torch.zeros(b, dtype=torch.long) if phased else None
    tasks = []
    for i, (e, t) in enumerate(rows):
        ep = episodes[e]
        last = ep.length - 1
        image[i] = ep.base.images[t]
        frames = [t] + [min(t + (k + 1) * cfg.frame_stride, last) for k in range(nf)]
        for k in range(nf):
            future[i, k] = ep.base.images[frames[k + 1]]
            future_valid[i, k] = t + (k + 1) * cfg.frame_stride <= last
        if latents is not None:
            latents[i] = ep.latents[frames]  # type: ignore[index]
        steps = torch.arange(t, t + h)
        actions[i] = ep.action[steps.clamp(max=last)]
        action_valid[i] = steps <= last
        state[i] = ep.state[t]
        prev[i] = ep.base.prev_action[t]
        z[i], z_prev[i] = ep.z[t], ep.z_prev[t]
        t_norm[i] = t / mean_length
        gate_t[i], gate_v[i] = ep.gate_target[t], ep.gate_valid[t]
        if anchor_uv is not None and anchor_valid is not None:
            anchor_uv[i], anchor_valid[i] = ep.anchor_uv[t], ep.anchor_valid[t]  # type: ignore[index]
        if anchor_phase is not None:
            anchor_phase[i] = ep.anchor_phase[t]  # type: ignore[index]
        tasks.append(ep.base.task)
    tokens, tmask = text.batch(tasks)
    with torch.no_grad():
        tokens = progress.text(tokens)
    return WAMBatch(
        image=image.float() / 255.0,
        future_images=future.float() / 255.0,
        future_valid=future_valid,
        state=state,
        text=tokens,
        text_mask=tmask,
        z=z,
        z_prev=z_prev,
        prev_action=prev,
        t_norm=t_norm,
        actions=actions,
        action_valid=action_valid,
        gate_target=gate_t,
        gate_valid=gate_v,
        latents=latents,
        anchor_uv=anchor_uv,
        anchor_valid=anchor_valid,
        anchor_phase=anchor_phase,
    )


def attach_anchors(
    dataset: Path, episodes: list[WAMEpisode], cfg: WAMConfig, phase_threshold: float | None = None
) -> None:
    """wam.anchors > 0: the targets of the anchor head (``anchors.anchor_targets``) of every frame of ``episodes``,
    from the dataset's prowam.ee_pos and prowam.anchor_gripper (``label-gates``) and ``cfg.camera``; with
    wam.anchor_frame also each frame's phase, from the (normalised, end-effector) gripper command (GRIPPER_COLUMN
    of the actions), and ``phase_threshold`` (``anchors.phase_threshold`` of the training actions)."""
    if cfg.anchors == 0:
        return
    if cfg.camera is None:
        raise DataError(f"wam.anchors = {cfg.anchors} needs [model.camera], the calibration of the camera the WAM sees")
    ds = Dataset(dataset).lerobot()
    missing = [k for k in (EE_POS, ANCHOR_GRIPPER) if k not in ds.meta.features]
    if missing:
        raise DataError(f"{dataset}: no {', '.join(missing)} feature (run `prowam label-gates` first)")
    table = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(table["episode_index"])
    ee, flag = _column(table, EE_POS), _column(table, ANCHOR_GRIPPER)[:, 0]
    for ep in episodes:
        rows = np.flatnonzero(ep_col == ep.base.episode_index)
        uv, valid, where = anchor_targets(ee[rows], flag[rows], cfg.camera, cfg.anchors)
        if not valid.any():
            logger.warning("%s: episode %d has no gripper anchor in view", dataset, ep.base.episode_index)
        ep.anchor_uv, ep.anchor_valid, ep.anchor_pos = torch.from_numpy(uv), torch.from_numpy(valid), where
        if cfg.anchor_frame:
            if phase_threshold is None or ep.action.shape[1] <= GRIPPER_COLUMN:
                raise DataError(f"{dataset}: wam.anchor_frame needs a gripper command (a dim after the arm's)")
            phases = gripper_phases(ep.action[:, GRIPPER_COLUMN].numpy(), phase_threshold, cfg.anchor_switch_delay)
            ep.anchor_phase = torch.from_numpy(phases)


@torch.no_grad()
def attach_latents(episodes: list[WAMEpisode], frames: dict[int, torch.Tensor], encoder: Any, batch: int = 128) -> None:
    """Encode every frame of ``episodes`` once with the frozen ``encoder`` (frames uint8 (T, 3, H, W) by
    episode index) and keep the latents (T, S, C) in the episodes, so ``collate`` need not encode."""
    for ep in episodes:
        x = frames[ep.base.episode_index]
        ep.latents = torch.cat(
            [encoder.encode(x[s : s + batch].float()[:, None] / 255.0)[:, 0] for s in range(0, x.shape[0], batch)]
        )  # (T, S, C)


class FrameSampler:
    """B frames per step drawn uniformly over all frames of the training episodes.

    The draw of step s is a pure function of (seed, s), so a resumed run sees the same batches,
    and a rank of a multi-process run can take its share of the same global batch.
    """

    def __init__(self, episodes: list[WAMEpisode], batch: int, seed: int) -> None:
        self.index = [(e, t) for e, ep in enumerate(episodes) for t in range(ep.length)]
        self.batch = batch
        self.seed = seed

    def at(self, step: int) -> list[tuple[int, int]]:
        rng = np.random.default_rng([self.seed, step])
        picks = rng.integers(0, len(self.index), size=self.batch)
        return [self.index[i] for i in picks.tolist()]


def prepare(
    dataset: Path, p_config: dict[str, Any], progress_model: ProgressModel, action_space: str = "joint"
) -> tuple[WAMDataset, TaskText]:
    """The dataset with its cached Z_t and the task text, for the SS-DTPE of ``p_config`` (training and eval)."""
    image_size = progress_model.encoder.cfg.image_size
    image_key = p_config.get("image_key") or None
    dataset = Dataset(dataset)  # opened once for both readers below
    episodes = load_episodes(dataset, image_key, image_size)
    text = task_text(text_encoder_for(p_config), episodes, dataset)
    return load_wam_dataset(dataset, episodes, image_key, progress_model, text, action_space), text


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


def normalizers(config: dict[str, Any]) -> tuple[Normalizer, Normalizer]:
    """(state, action) normalisers recorded in a stage-2 config."""
    return Normalizer.from_dict(config["state_norm"]), Normalizer.from_dict(config["action_norm"])


def joint_action_normalizer(config: dict[str, Any]) -> Normalizer:
    """The normaliser of the dataset's own (joint-target) actions, which SS-DTPE reads as a_{t-1}."""
    return Normalizer.from_dict(config.get("joint_action_norm") or config["action_norm"])
