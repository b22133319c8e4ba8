"""``prowam eval RUN DATASET --stage progress``: how well s_t tracks progress on held-out episodes.

Per episode and overall: Spearman (VOC) and Kendall correlation of the predicted
semantic completion s_t = E_{j ~ pi_t}[j] with time, the fraction of adjacent steps
that go backwards, and the mean absolute error of s_t against mu_t = 1 + r_t (M - 1).
Writes ``metrics.json`` (naming checkpoint, dataset and episodes) and two PNGs:
progress curves, and the cosine-similarity matrix of the progress tokens over time.

A frame counter would score well on all of those, so two evidence checks go with them:
how far s_t moves (mean |s_t - s_t'| as a fraction of the prefix axis M - 1) when the
episode is replayed with every observation frozen at the first frame, and with every
previous action replaced by the dataset mean (0 after normalisation). Near 0 means the
encoder ignores that input and counts steps.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prowam_model.episodes import EpisodeData, load_episodes
from prowam_model.progress.model import ProgressModel, TaskText, load_progress_run, task_text
from prowam_model.text import text_encoder_for


@dataclass
class EpisodeRollout:
    episode_index: int
    task: str
    s_hat: np.ndarray  # (T,) expected prefix position
    mu: np.ndarray  # (T,) mu_t
    z: np.ndarray  # (T, D) progress tokens averaged over P
    num_tokens: int  # M


ABLATIONS = ("observation", "action")  # evidence checks: frozen first frame, mean previous action


def ablate(ep: EpisodeData, what: str) -> EpisodeData:
    """``ep`` with its observations frozen at frame 0, or its previous actions at the dataset mean."""
    if what == "observation":
        return replace(ep, images=ep.images[:1].expand_as(ep.images).contiguous())
    if what == "action":
        return replace(ep, prev_action=torch.zeros_like(ep.prev_action))  # normalised: 0 = the mean action
    raise ValueError(f"ablate: {what!r} is not one of {ABLATIONS}")


def evidence_sensitivity(
    model: ProgressModel, episodes: list[EpisodeData], text: TaskText, rollouts: list[EpisodeRollout]
) -> dict[str, dict[int, float]]:
    """Per ablation and episode: mean |s_t - s_t(ablated)| / (M - 1)."""
    out: dict[str, dict[int, float]] = {}
    for what in ABLATIONS:
        ablated = rollout(model, [ablate(ep, what) for ep in episodes], text)
        out[what] = {
            r.episode_index: float(np.mean(np.abs(r.s_hat - a.s_hat)) / max(r.num_tokens - 1, 1))
            for r, a in zip(rollouts, ablated, strict=True)
        }
    return out


@torch.no_grad()
def rollout(model: ProgressModel, episodes: list[EpisodeData], text: TaskText) -> list[EpisodeRollout]:
    """Run SS-DTPE over each episode from t = 0, one frame at a time (as online)."""
    enc = model.encoder
    out = []
    for ep in episodes:
        tokens, tmask = text.batch([ep.task])
        tokens = model.text(tokens)
        state = enc.initial_state(1, torch.device("cpu"))
        t = torch.arange(ep.length)
        is_first = (t == 0)[None]
        z, _ = enc(
            ep.images[None].float() / 255.0,
            ep.prev_action[None],
            is_first,
            tokens,
            tmask,
            t[None].float() / enc.cfg.mean_episode_length,
            state,
        )  # (1, T, P, D)
        logits = enc.prefix_logits(z, tokens, ep.prefix_mask[None])  # (1, T, M)
        s_hat = enc.expected_position(logits)[0].numpy()
        m = int(ep.prefix_mask.sum())
        out.append(
            EpisodeRollout(
                ep.episode_index, ep.task, s_hat, 1.0 + ep.progress_time.numpy() * (m - 1), z[0].mean(dim=1).numpy(), m
            )
        )
    return out


def progress_metrics(r: EpisodeRollout) -> dict[str, float]:
    from scipy.stats import kendalltau, spearmanr

    t = np.arange(len(r.s_hat))
    constant = np.ptp(r.s_hat) == 0
    return {
        "frames": len(t),
        "spearman": 0.0 if constant else float(spearmanr(r.s_hat, t).statistic),  # VOC
        "kendall": 0.0 if constant else float(kendalltau(r.s_hat, t).statistic),
        "backward_fraction": float(np.mean(np.diff(r.s_hat) < 0)) if len(t) > 1 else 0.0,
        "mae_vs_mu": float(np.mean(np.abs(r.s_hat - r.mu))),
        "num_tokens": r.num_tokens,
    }


def plot_progress(path: Path, rollouts: list[EpisodeRollout]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for r in rollouts:
        (line,) = ax.plot(r.s_hat, label=f"episode {r.episode_index}")
        ax.plot(r.mu, linestyle="--", color=line.get_color(), alpha=0.5)
    ax.set_xlabel("frame t")
    ax.set_ylabel("s_t (solid), mu_t (dashed)")
    ax.set_title("predicted semantic completion on held-out episodes")
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_similarity(path: Path, r: EpisodeRollout) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    z = r.z / np.maximum(np.linalg.norm(r.z, axis=1, keepdims=True), 1e-8)
    sim = z @ z.T  # (T, T) cosine similarity of the progress tokens over time
    fig, ax = plt.subplots(figsize=(5, 4.3), constrained_layout=True)
    im = ax.imshow(sim, cmap="viridis", vmin=-1, vmax=1)
    ax.set_xlabel("frame")
    ax.set_ylabel("frame")
    ax.set_title(f"progress-token cosine similarity, episode {r.episode_index}")
    fig.colorbar(im, ax=ax)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def evaluate_progress(
    run: Path,
    dataset: Path | None,
    out: Path | None = None,
    episodes: list[int] | None = None,
    checkpoint: Path | None = None,
) -> dict[str, Any]:
    """Metrics of a stage-1 run on held-out episodes (the run's split unless ``episodes``)."""
    config, model, ckpt = load_progress_run(run, checkpoint)
    dataset = Path(dataset or config["dataset"])
    image_size = tuple(model.encoder.cfg.image_size)
    all_eps = load_episodes(dataset, config.get("image_key") or None, image_size)
    wanted = episodes if episodes is not None else config["val_episodes"]
    eps = [e for e in all_eps if e.episode_index in set(wanted)]
    if not eps:
        raise ValueError(f"{dataset}: none of the episodes {wanted} is in the dataset")
    text = task_text(text_encoder_for(config), all_eps, dataset)
    rollouts = rollout(model, eps, text)
    per = {str(r.episode_index): progress_metrics(r) for r in rollouts}
    for what, by_episode in evidence_sensitivity(model, eps, text, rollouts).items():
        for index, value in by_episode.items():
            per[str(index)][f"sensitivity_{what}"] = value
    keys = ("spearman", "kendall", "backward_fraction", "mae_vs_mu", *(f"sensitivity_{w}" for w in ABLATIONS))
    overall = {k: float(np.mean([m[k] for m in per.values()])) for k in keys}
    out = Path(out) if out else Path(run) / "eval_progress"
    out.mkdir(parents=True, exist_ok=True)
    plot_progress(out / "progress_curves.png", rollouts)
    plot_similarity(out / "progress_similarity.png", rollouts[0])
    metrics = {
        "stage": "progress",
        "checkpoint": str(ckpt),
        "dataset": str(dataset),
        "episodes": [r.episode_index for r in rollouts],
        "per_episode": per,
        "overall": overall,
        "plots": ["progress_curves.png", "progress_similarity.png"],
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    return metrics
