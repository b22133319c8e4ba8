"""Offline evaluation of a stage-2 run on its held-out episodes (``prowam eval RUN DATASET``).

Per frame t of every held-out episode: the action chunk is sampled by Euler flow matching
from a fixed seed and compared with the recorded a_t..a_{t+H_a-1} (dataset units; steps past
the episode's end are skipped); the gate d_t is compared with the weak labels on valid
frames (accuracy at 0.5, BCE, AUROC); the local relevance omega (mean over layers and Euler
steps) gives the top-20% mass and the split across future frames, by gate label; the
frozen SS-DTPE's progress metrics come from stage 1's evaluator. Writes ``metrics.json``
(naming checkpoint, dataset and episodes) and PNGs.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prowam_model.episodes import DataError
from prowam_model.progress.eval import progress_metrics, rollout
from prowam_model.wam.data import WAMEpisode, attach_anchors, cache_latents, collate, normalizers, prepare
from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.model import ProWAM, set_euler_steps
from prowam_model.wam.runs import load_wam_run


@dataclass
class EpisodeTrace:
    episode_index: int
    task: str
    frames: np.ndarray  # (N,) evaluated frame indices
    gate: np.ndarray  # (N,) d_t
    gate_target: np.ndarray  # (N,)
    gate_valid: np.ndarray  # bool (N,)
    top20: np.ndarray  # (N,) top-20% mass of omega / F
    frame_share: np.ndarray  # (N, N_f) share of omega / F per future latent frame
    abs_err: np.ndarray  # (N, H_a, A) |a_hat - a| in dataset units, NaN past the end
    anchor_err: np.ndarray | None = None  # (N, K) wam.anchors: distance to the anchor's pixel, normalised units


def relevance_stats(omega: torch.Tensor, future_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-20% mass and per-future-frame share of omega (B, F) normalised to sum 1: (B,), (B, N_f)."""
    w = omega / omega.sum(-1, keepdim=True)  # (B, F)
    k = max(1, math.ceil(0.2 * w.shape[-1]))
    top = w.topk(k, dim=-1).values.sum(-1)  # (B,)
    share = w.reshape(w.shape[0], future_frames, -1).sum(-1)  # (B, N_f)
    return top, share


@torch.no_grad()
def trace_episode(
    model: ProWAM,
    cfg: WAMConfig,
    ep: WAMEpisode,
    text: Any,
    action_denorm: Any,
    stride: int,
    seed: int,
    mean_length: float,
    batch: int = 32,
    perturb_future: Any = None,
) -> EpisodeTrace:
    frames = np.arange(0, ep.length, stride)
    gates, tops, shares, errs, anchor_errs = [], [], [], [], []
    for start in range(0, len(frames), batch):
        rows = [(0, int(t)) for t in frames[start : start + batch]]
        b = collate([ep], rows, cfg, text, model.progress, mean_length)
        record: dict[str, list[torch.Tensor]] = {}
        gen = torch.Generator().manual_seed(seed + start)
        extra = {"perturb_future": perturb_future} if perturb_future is not None else {}
        actions, _, d = model.wam.sample(b, generator=gen, record=record, **extra)
        pred = action_denorm(actions.numpy())  # (B, H_a, A)
        truth = action_denorm(b.actions.numpy())
        err = np.abs(pred - truth)
        err[~b.action_valid.numpy()] = np.nan
        errs.append(err)
        gates.append(d.numpy())
        found = model.wam.anchors(b) if b.anchor_uv is not None and b.anchor_valid is not None else None
        if found is not None:
            dist = (found[1] - b.anchor_uv).norm(dim=-1).numpy()  # (B, K)
            anchor_errs.append(np.where(b.anchor_valid.numpy(), dist, np.nan))
        if record.get("omega"):
            omega = torch.stack(record["omega"]).mean(0)  # (B, F) mean over layers and steps
            top, share = relevance_stats(omega, cfg.future_frames)
            tops.append(top.numpy())
            shares.append(share.numpy())
    nf = cfg.future_frames
    return EpisodeTrace(
        episode_index=ep.base.episode_index,
        task=ep.base.task,
        frames=frames,
        gate=np.concatenate(gates),
        gate_target=ep.gate_target.numpy()[frames],
        gate_valid=ep.gate_valid.numpy()[frames],
        top20=np.concatenate(tops) if tops else np.full(len(frames), np.nan),
        frame_share=np.concatenate(shares) if shares else np.full((len(frames), nf), np.nan),
        abs_err=np.concatenate(errs),
        anchor_err=np.concatenate(anchor_errs) if anchor_errs else None,
    )


def gate_metrics(gate: np.ndarray, target: np.ndarray, valid: np.ndarray) -> dict[str, float | int | None]:
    """Accuracy at 0.5, BCE and AUROC of d_t against y^d on valid frames (AUROC None with one class)."""
    from sklearn.metrics import roc_auc_score

    g, y = gate[valid], target[valid]
    if len(g) == 0:
        return {"frames": 0, "accuracy": None, "bce": None, "auroc": None}
    p = np.clip(g, 1e-6, 1 - 1e-6)
    bce = float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))
    auroc = float(roc_auc_score(y, g)) if len(np.unique(y)) == 2 else None
    return {
        "frames": int(len(g)),
        "positive_fraction": float(np.mean(y)),
        "accuracy": float(np.mean((g > 0.5) == (y > 0.5))),
        "bce": bce,
        "auroc": auroc,
    }


def action_metrics(errs: np.ndarray) -> dict[str, Any]:
    """L1 and MSE overall and by horizon step, over the steps inside the episode; errs (N, H_a, A)."""
    l1_step = np.nanmean(errs, axis=(0, 2))
    mse_step = np.nanmean(errs**2, axis=(0, 2))
    return {
        "l1": float(np.nanmean(errs)),
        "mse": float(np.nanmean(errs**2)),
        "l1_by_step": [float(x) for x in l1_step],
        "mse_by_step": [float(x) for x in mse_step],
        "l1_by_dim": [float(x) for x in np.nanmean(errs, axis=(0, 1))],
    }


def anchor_metrics(traces: list[EpisodeTrace], cfg: WAMConfig) -> dict[str, Any]:
    """wam.anchors: per anchor, the median and 90th percentile distance (camera pixels) between the head's
    position and the anchor's projected pixel, over the frames it counts for, and the share within 1 pixel."""
    if cfg.camera is None or any(t.anchor_err is None for t in traces):
        return {"available": False}
    err = np.concatenate([t.anchor_err for t in traces])  # type: ignore[misc]  # (N, K)
    px = err * max(cfg.camera.width, cfg.camera.height) / 2.0  # normalised units -> camera pixels
    out: dict[str, Any] = {"available": True, "camera_pixels": [cfg.camera.width, cfg.camera.height]}
    for k in range(px.shape[1]):
        e = px[:, k][~np.isnan(px[:, k])]
        out[f"anchor_{k + 1}"] = (
            {
                "frames": int(len(e)),
                "median_px": float(np.median(e)),
                "p90_px": float(np.percentile(e, 90)),
                "within_1px": float(np.mean(e <= 1.0)),
            }  # fmt: skip
            if len(e)
            else {"frames": 0}
        )
    return out


def relevance_by_label(traces: list[EpisodeTrace]) -> dict[str, Any]:
    top = np.concatenate([t.top20 for t in traces])
    share = np.concatenate([t.frame_share for t in traces])
    y = np.concatenate([t.gate_target for t in traces])
    v = np.concatenate([t.gate_valid for t in traces])
    if np.isnan(top).all():
        return {"available": False}
    out: dict[str, Any] = {"available": True}
    for name, keep in (("all", np.ones_like(v)), ("transit_y1", v & (y > 0.5)), ("interaction_y0", v & (y <= 0.5))):
        if keep.sum() == 0:
            continue
        out[name] = {
            "frames": int(keep.sum()),
            "top20_mass": float(np.mean(top[keep])),
            "future_frame_share": [float(x) for x in share[keep].mean(0)],
        }
    return out


def plot_gates(path: Path, traces: list[EpisodeTrace]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(traces), 1, figsize=(8, 2.2 * len(traces)), squeeze=False)
    for ax, t in zip(axes[:, 0], traces, strict=True):
        ax.plot(t.frames, t.gate, label="d_t", color="tab:blue")
        y = np.where(t.gate_valid, t.gate_target, np.nan)
        ax.step(t.frames, y, where="mid", label="weak label y (valid)", color="tab:orange", alpha=0.8)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"episode {t.episode_index}", fontsize=9)
        ax.set_ylabel("gate")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_relevance(path: Path, traces: list[EpisodeTrace]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(traces), 1, figsize=(8, 2.2 * len(traces)), squeeze=False)
    for ax, t in zip(axes[:, 0], traces, strict=True):
        ax.plot(t.frames, t.top20, label="top-20% mass of omega")
        for k in range(t.frame_share.shape[1]):
            ax.plot(t.frames, t.frame_share[:, k], label=f"share of future frame {k + 1}", alpha=0.8)
        ax.set_title(f"episode {t.episode_index}", fontsize=9)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def held_out_episodes(
    config: dict[str, Any], model: ProWAM, dataset: Path, episodes: list[int] | None = None
) -> tuple[list[WAMEpisode], Any]:
    """The run's held-out episodes (or ``episodes``) of ``dataset`` as its trainer saw its training ones:
    in the run's action space, latents cached, anchor targets attached; and the instruction features."""
    cfg = WAMConfig.from_dict(config["model"])
    data, text = prepare(dataset, config["progress_config"], model.progress, cfg.action_space)
    wanted = episodes if episodes is not None else [int(i) for i in config["val_episodes"]]
    held = [e for e in data.episodes if e.base.episode_index in wanted]
    if not held:
        raise DataError(f"{dataset}: none of the episodes {wanted} is in the dataset")
    cache_latents(dataset, data, held, model.wam)
    if cfg.anchors and isinstance(model.wam, JointWAM):
        threshold = float(model.wam.phase_threshold) if cfg.anchor_frame else None
        attach_anchors(dataset, held, cfg, threshold)
    return held, text


def evaluate_wam(
    run: Path,
    dataset: Path | None = None,
    out: Path | None = None,
    checkpoint: Path | None = None,
    episodes: list[int] | None = None,
    stride: int = 1,
    seed: int = 0,
    euler_steps: int | None = None,
) -> dict[str, Any]:
    """Metrics of ``run`` on its held-out episodes (or ``episodes``) of ``dataset``; writes metrics.json + PNGs.

    ``euler_steps`` overrides the run's number of Euler steps per chunk."""
    config, model, ckpt = load_wam_run(run, checkpoint)
    if euler_steps is not None:
        set_euler_steps(model.wam, euler_steps)
    dataset = Path(dataset or config["dataset"])
    cfg = WAMConfig.from_dict(config["model"])
    held, text = held_out_episodes(config, model, dataset, episodes)
    _, action_norm = normalizers(config)
    traces = [
        trace_episode(model, cfg, ep, text, action_norm.inverse, stride, seed, cfg.mean_episode_length) for ep in held
    ]
    errs = np.concatenate([t.abs_err for t in traces])
    gate = np.concatenate([t.gate for t in traces])
    y = np.concatenate([t.gate_target for t in traces])
    valid = np.concatenate([t.gate_valid for t in traces])
    prog = [progress_metrics(r) for r in rollout(model.progress, [e.base for e in held], text)]
    metrics: dict[str, Any] = {
        "checkpoint": str(ckpt),
        "dataset": str(dataset.resolve()),
        "episodes": [t.episode_index for t in traces],
        "variant": cfg.variant,
        "frame_stride": stride,
        "euler_steps": euler_steps or cfg.flow.infer_steps,
        "action": action_metrics(errs),
        "gate": gate_metrics(gate, y, valid) if model.wam.hpim is not None else {"available": False},
        "relevance": relevance_by_label(traces),
        "anchors": anchor_metrics(traces, cfg),
        "progress": {
            "mean_spearman": float(np.mean([p["spearman"] for p in prog])),
            "mean_kendall": float(np.mean([p["kendall"] for p in prog])),
            "per_episode": prog,
        },
        "per_episode": [
            {
                "episode": t.episode_index,
                "action_l1": float(np.nanmean(t.abs_err)),
                "gate": gate_metrics(t.gate, t.gate_target, t.gate_valid) if model.wam.hpim is not None else None,
            }
            for t in traces
        ],
    }
    out = Path(out) if out else Path(run) / "eval_wam"
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if model.wam.hpim is not None:
        plot_gates(out / "gate.png", traces)
        if metrics["relevance"].get("available"):
            plot_relevance(out / "relevance.png", traces)
    metrics["out"] = str(out)
    return metrics
