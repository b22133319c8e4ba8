"""Online ProWAM: ``reset()``, then ``act(observation, instruction)`` once per control tick.

As the paper's "Online Inference": at the start of an episode the SS-DTPE progress memory is
reset and the start-action token is used; at every tick SS-DTPE is updated from the current
observation, the previously executed action and the instruction; every ``n_action_steps``
ticks the WAM (with HPIM on the fresh Z_t) samples a new action chunk. ``act`` returns the
remaining chunk (k, A) in dataset units; its row 0 is the action to execute now, and that row
is what the next tick feeds back to SS-DTPE as a_{t-1}.

Two speed-ups for real-time control (``bench/bench_policy.py`` measures them):

- the WAM samples with the context's keys and values cached across the Euler steps, under
  ``torch.inference_mode``; ``euler_steps`` overrides the run's ``flow.infer_steps``;
- ``async_lead = L > 0``: the next chunk is sampled in a background thread, started L ticks before
  the current one runs out, from that tick's observation and Z_t; when it takes over, its first L
  actions (for the ticks already executed from the old chunk) are skipped, as LeRobot's
  asynchronous inference aligns chunks. A tick then waits only if sampling took longer than L
  control periods. ``async_lead = 0`` (default) samples synchronously. An episode's first chunk has no
  earlier observation to start from: by default its first tick samples it; given the env's hold action
  (``reset(hold_action=...)``, the command that keeps the robot where it is), it is sampled in the
  background too while the robot holds still for L ticks, and then executed from its first action (the
  robot has not moved), so no tick samples a chunk itself. The cores are split while
  a chunk is in flight: the sampler thread runs torch on ``sampler_threads`` (default: torch's
  thread count less one, at least one) and the ticks meanwhile on one, since two thread teams
  on the same cores slow both (on 2 cores the switching tick waited 3 to 5 times longer).
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from prowam_data.constants import OBS_STATE
from prowam_model.progress.ss_dtpe import ProgressState
from prowam_model.text import text_encoder_for
from prowam_model.wam.anchors import phase_at
from prowam_model.wam.data import joint_action_normalizer, normalizers
from prowam_model.wam.ee_actions import GRIPPER_COLUMN, EEActionSpace
from prowam_model.wam.joint_wam import JointWAM, WAMBatch, WAMConfig
from prowam_model.wam.model import ProWAM, set_euler_steps
from prowam_model.wam.runs import load_wam_run


class PolicyError(ValueError):
    """An observation the policy cannot use (missing key, wrong shape); the message names it."""


class ProWAMPolicy:
    """A stage-2 run as an online policy (CPU or GPU, one environment at a time)."""

    def __init__(
        self,
        model: ProWAM,
        config: dict[str, Any],
        n_action_steps: int | None = None,
        device: str = "cpu",
        seed: int = 0,
        euler_steps: int | None = None,
        async_lead: int = 0,
        sampler_threads: int | None = None,
        kv_cache: bool = True,
        anchor_latch: bool = True,
        async_inpaint: bool = False,
        gripper_min_hold: int = 0,
    ) -> None:
        self.model = model.to(device).eval()
        self.config = config
        self.cfg = WAMConfig.from_dict(config["model"])
        self.device = torch.device(device)
        self.n_action_steps = int(n_action_steps or max(1, self.cfg.action_horizon // 2))
        if not 1 <= self.n_action_steps <= self.cfg.action_horizon:
            raise ValueError(f"n_action_steps {self.n_action_steps} must be in [1, H_a = {self.cfg.action_horizon}]")
        if not 0 <= async_lead <= self.n_action_steps or async_lead + self.n_action_steps > self.cfg.action_horizon:
            raise ValueError(
                f"async_lead {async_lead} must be in [0, n_action_steps = {self.n_action_steps}] with "
                f"async_lead + n_action_steps <= H_a = {self.cfg.action_horizon}"
            )
        self.async_lead = async_lead
        # asynchronous mode, small backbone: the next chunk's first async_lead actions are fixed to the ones
        # the robot executes from the current chunk meanwhile, and the rest is sampled to continue them
        if async_inpaint and not isinstance(model.wam, JointWAM):
            raise ValueError("async_inpaint needs the small backbone (JointWAM); the Fast-WAM sampler is LeRobot's")
        self.async_inpaint = async_inpaint
        # torch threads of the background sampler; the ticks run on one thread while it samples
        self.sampler_threads = max(1, torch.get_num_threads() - 1) if sampler_threads is None else sampler_threads
        if self.sampler_threads < 1:
            raise ValueError(f"sampler_threads {sampler_threads} must be at least 1")
        self.kv_cache = kv_cache  # small backbone: the context's keys and values computed once per chunk
        # small backbone: rewrites the imagined future latents before every Euler step (wam.analysis)
        self.perturb_future: Any = None
        if euler_steps is not None:
            set_euler_steps(self.model.wam, euler_steps)
        self.state_norm, self.action_norm = normalizers(config)
        self.joint_action_norm = joint_action_normalizer(config)  # a_{t-1} for SS-DTPE, in the dataset's units
        # action_space = "ee": chunks of end-effector targets, joint targets by inverse kinematics (wam.ee_actions)
        self.ee = EEActionSpace.from_dict(config["ee_actions"]) if config.get("ee_actions") else None
        self._state_raw: np.ndarray | None = None
        # wam.anchors: keep the anchor head's positions from the episode's first frame (the scene before the arm
        # covers it) instead of locating the anchors again in every chunk's frame
        self.anchor_latch = anchor_latch
        self._gripper_threshold: float | None = None  # wam.anchor_frame: the phase's threshold, dataset units
        if self.cfg.anchor_frame and self.ee is not None:
            thr = float(self.model.wam.phase_threshold)
            mean, std = float(self.action_norm.mean[GRIPPER_COLUMN]), float(self.action_norm.std[GRIPPER_COLUMN])
            self._gripper_threshold = thr * std + mean
        # end-effector chunks: once the executed gripper command crosses the phase threshold it keeps that side
        # for at least this many ticks (0: off), so a chunk whose sampled command flickers around the threshold
        # neither drops the cube a tick after closing on it nor advances the phase with a close it never made
        if gripper_min_hold < 0:
            raise ValueError(f"gripper_min_hold must be >= 0 ticks, got {gripper_min_hold}")
        if gripper_min_hold and self._gripper_threshold is None:
            raise ValueError("gripper_min_hold needs a run with end-effector chunks in the anchor frame (anchor_frame)")
        self.gripper_min_hold = gripper_min_hold
        self.image_key = str(config["image_key"])
        self.text_encoder = text_encoder_for(config["progress_config"])
        self.seed = seed
        self._text_cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self._executor: ThreadPoolExecutor | None = None
        self._pending: Future[tuple[np.ndarray, float, torch.Tensor]] | None = None
        self.reset()

    def close(self) -> None:
        """Stop the background sampler (asynchronous mode)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    @classmethod
    def from_run(cls, run: Path, checkpoint: Path | None = None, **kwargs: Any) -> ProWAMPolicy:
        config, model, _ = load_wam_run(run, checkpoint)
        return cls(model, config, **kwargs)

    # -- state ----------------------------------------------------------------------------

    def reset(self, seed: int | None = None, hold_action: np.ndarray | None = None) -> None:
        """A new episode: SS-DTPE memory back to Z_{-1}, start-action token next, empty chunk.

        ``hold_action`` (asynchronous mode; dataset units, (A,)): the command that keeps the robot where it is
        (``hold_action()`` of the prowam envs). The first tick then starts the episode's first chunk in the
        background and the first ``async_lead`` ticks execute this command."""
        if hold_action is not None:
            if not self.async_lead:
                raise ValueError("hold_action needs the asynchronous mode (async_lead > 0)")
            hold_action = np.asarray(hold_action, dtype=np.float32).reshape(-1)
            a_dim = self.joint_action_norm.mean.shape[0]  # the dataset's action, what act returns
            if hold_action.shape != (a_dim,) or not np.isfinite(hold_action).all():
                raise ValueError(f"hold_action must be {a_dim} finite values, got {hold_action.tolist()}")
        self._hold_action = hold_action
        if self._pending is not None:
            self._pending.result()  # a chunk still being sampled for the previous episode: let it finish
            self._pending = None
        enc = self.model.progress.encoder
        self._state: ProgressState = enc.initial_state(1, self.device)
        self._z_prev = enc.z_init.detach()[None].to(self.device)  # Z_{-1}
        self._prev_action = torch.zeros(1, enc.action_dim, device=self.device)
        self._t = 0
        self._queue: list[np.ndarray] = []
        self._queue_model: torch.Tensor | None = None  # the queue's actions as the WAM sampled them (normalised)
        self._generator = torch.Generator(device=self.device).manual_seed(self.seed if seed is None else seed)
        self.last_gate: float | None = None
        self._above: bool | None = None  # wam.anchor_frame: the last executed gripper command above the threshold
        self._crossings: list[int] = []  # ticks whose executed gripper command crossed the threshold
        self._last_gripper = 0.0  # the last executed gripper command (gripper_min_hold)
        self._anchor_uv: torch.Tensor | None = None  # anchor_latch: the first frame's anchor positions

    @property
    def phase(self) -> int:
        """wam.anchor_frame: the phase a chunk sampled at this tick starts in (``anchors.phase_at`` of the
        executed gripper commands)."""
        return phase_at(self._crossings, self._t, self.cfg.anchor_switch_delay)

    # -- inputs -----------------------------------------------------------------------------

    def _text(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        if instruction not in self._text_cache:
            enc = self.text_encoder.encode(instruction)
            feats = enc.features[None].to(self.device)  # (1, M, D) or ids (1, M, 1)
            mask = torch.ones(1, feats.shape[1], dtype=torch.bool, device=self.device)
            with torch.no_grad():
                feats = self.model.progress.text(feats)
            self._text_cache[instruction] = (feats, mask)
        return self._text_cache[instruction]

    def _image(self, observation: Mapping[str, Any]) -> torch.Tensor:
        if self.image_key not in observation:
            raise PolicyError(f"observation has no {self.image_key!r} (keys: {', '.join(sorted(observation))})")
        img = torch.as_tensor(np.asarray(observation[self.image_key]))
        if img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
            raise PolicyError(f"observation[{self.image_key!r}] must be an (H, W, 3) image, got {tuple(img.shape)}")
        if img.shape[-1] == 3 and img.shape[0] != 3:
            img = img.permute(2, 0, 1)  # (3, H, W)
        if img.dtype != torch.uint8:
            img = (img.float().clamp(0, 1) * 255).round().to(torch.uint8)  # a float image in [0, 1]
        size = tuple(self.cfg.image_size)
        frame = img[None].to(self.device)
        if tuple(frame.shape[-2:]) != size:  # the same resize as the training frames (data.load_episodes)
            frame = F.interpolate(frame.float(), size=size, mode="bilinear", antialias=True, align_corners=False)
            frame = frame.round().clamp(0, 255).to(torch.uint8)
        return frame.float() / 255.0  # (1, 3, H, W)

    def _state_vec(self, observation: Mapping[str, Any]) -> torch.Tensor:
        if OBS_STATE not in observation:
            raise PolicyError(f"observation has no {OBS_STATE!r}")
        s = np.asarray(observation[OBS_STATE], dtype=np.float32).reshape(-1)
        expected = self.state_norm.mean.shape[0] - (3 if self.ee is not None else 0)
        if s.shape != (expected,):
            raise PolicyError(f"observation[{OBS_STATE!r}] has {s.shape[0]} values, the run expects {expected}")
        self._state_raw = s
        if self.ee is not None:  # the end effector's position appended, as in training
            s = np.concatenate([s, self.ee.ee_position(s[None])[0]])
        return torch.from_numpy(self.state_norm(s))[None].to(self.device)

    # -- one tick ---------------------------------------------------------------------------

    def _batch(self, image: torch.Tensor, state: torch.Tensor, text: torch.Tensor, tmask: torch.Tensor,
               z: torch.Tensor) -> WAMBatch:  # fmt: skip
        dev, a_dim = self.device, self.model.wam.action_dim
        return WAMBatch(
            image=image,
            future_images=torch.zeros(1, self.cfg.future_frames, *image.shape[1:], device=dev),
            future_valid=torch.zeros(1, self.cfg.future_frames, dtype=torch.bool, device=dev),
            state=state,
            text=text,
            text_mask=tmask,
            z=z,
            z_prev=self._z_prev,
            prev_action=self._prev_action,
            t_norm=torch.tensor([self._t / self.cfg.mean_episode_length], device=dev),
            actions=torch.zeros(1, self.cfg.action_horizon, a_dim, device=dev),
            action_valid=torch.zeros(1, self.cfg.action_horizon, dtype=torch.bool, device=dev),
            gate_target=torch.zeros(1, device=dev),
            gate_valid=torch.zeros(1, dtype=torch.bool, device=dev),
            anchor_phase=torch.tensor([self.phase], device=dev) if self.cfg.anchor_frame else None,
        )

    def _plan(
        self, batch: WAMBatch, skip: int, state: np.ndarray | None = None, prefix: torch.Tensor | None = None
    ) -> tuple[np.ndarray, float, torch.Tensor]:
        """Sample a chunk: its actions skip .. skip + n_action_steps - 1 in dataset units, d_t, and the same
        actions as the WAM sampled them (normalised, (n, A)). With end-effector chunks, ``state`` (the
        measured state) starts the inverse kinematics; ``prefix`` (skip, A) fixes the first ``skip``."""
        with torch.inference_mode():  # thread-local: the background sampler sets it itself
            wam = self.model.wam
            extra: dict[str, Any] = {}
            if isinstance(wam, JointWAM):  # the small backbone's options
                extra = {"kv_cache": self.kv_cache, "perturb_future": self.perturb_future}
                if self.anchor_latch and wam.anchor_head is not None:
                    if self._anchor_uv is None:  # the episode's first chunk
                        self._anchor_uv = wam.anchor_head(batch.image, batch.text, batch.text_mask)[1]
                    extra["anchor_uv"] = self._anchor_uv
                if prefix is not None:
                    extra["action_prefix"] = prefix[None]
            actions, _, d = wam.sample(batch, generator=self._generator, **extra)
        sampled = actions[0, skip : skip + self.n_action_steps]  # (n, A) normalised
        chunk = self.action_norm.inverse(sampled.cpu().numpy())  # (n, A)
        if self.ee is not None:
            assert state is not None
            chunk = self.ee.to_joint(chunk, state)  # (n, 9 + A_other) -> joint targets (n, A)
        return chunk, float(d[0]), sampled

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """The remaining action chunk (k, A) in dataset units, k <= n_action_steps; row 0 is executed now."""
        if self._pending is None:
            return self._act(observation, instruction)
        threads = torch.get_num_threads()  # thread-local in torch: the sampler thread keeps its own
        torch.set_num_threads(1)  # a chunk is being sampled on the other cores
        try:
            return self._act(observation, instruction)
        finally:
            torch.set_num_threads(threads)

    def _submit(self, batch: WAMBatch, skip: int, prefix: torch.Tensor | None) -> None:
        """Start sampling a chunk in the background thread (asynchronous mode)."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="prowam-policy", initializer=torch.set_num_threads,
                initargs=(self.sampler_threads,),
            )  # fmt: skip
        self._pending = self._executor.submit(self._plan, batch, skip, self._state_raw, prefix)

    @torch.inference_mode()
    def _act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        enc = self.model.progress.encoder
        image = self._image(observation)
        state = self._state_vec(observation)
        text, tmask = self._text(instruction)
        is_first = torch.tensor([self._t == 0], device=self.device)
        t_norm = enc.cfg.normalise_time(torch.tensor([self._t], device=self.device))
        z, self._state = enc.step(image, self._prev_action, is_first, text, tmask, t_norm, self._state)
        if self._t == 0 and self._hold_action is not None:  # the first chunk in the background; hold meanwhile
            self._queue = [self._hold_action.copy() for _ in range(self.async_lead)]
            self._submit(self._batch(image, state, text, tmask, z), skip=0, prefix=None)
        if not self._queue:
            if self._pending is not None:  # asynchronous: the chunk started async_lead ticks ago
                chunk, self.last_gate, self._queue_model = self._pending.result()
                self._pending = None
            else:  # synchronous, or the first tick of an episode
                batch = self._batch(image, state, text, tmask, z)
                chunk, self.last_gate, self._queue_model = self._plan(batch, 0, self._state_raw)
            self._queue = list(chunk)
        if self.async_lead and len(self._queue) == self.async_lead and self._pending is None:
            batch = self._batch(image, state, text, tmask, z)  # this tick's inputs; sampled while it executes
            prefix = None
            if self.async_inpaint and self._queue_model is not None:  # the actions executed while it samples
                prefix = self._queue_model[-self.async_lead :]  # (async_lead, A)
            self._submit(batch, self.async_lead, prefix)
        if self._gripper_threshold is not None and self.ee is not None:  # the phase the next chunk starts in
            col = self.ee.other_cols[0]
            above = bool(self._queue[0][col] > self._gripper_threshold)
            holding = bool(self._crossings) and self._t - self._crossings[-1] < self.gripper_min_hold
            if self._above is not None and above != self._above and holding:
                self._queue[0] = self._queue[0].copy()
                self._queue[0][col] = self._last_gripper  # still within the hold: the last command on this side
                above = self._above
            if self._above is not None and above != self._above:
                self._crossings.append(self._t)
            self._above = above
            self._last_gripper = float(self._queue[0][col])
        chunk = np.stack(self._queue)
        executed = self._queue.pop(0)
        self._prev_action = torch.from_numpy(self.joint_action_norm(executed))[None].to(self.device)  # a_{t-1}
        self._z_prev = z
        self._t += 1
        return chunk
