"""The paper's analyses of a stage-2 run ("Does imagination help"), as ``prowam eval --analysis NAME``.

- ``failure-stages`` (closed loop): the failed rollouts counted by the task stage where they
  failed (the first of grasp / transport / place not completed), drawn in ``failure_stages.png``.
- ``future-perturbation``: the imagined future latents the actions attend to are replaced, one
  horizon group at a time, by Gaussian noise of the latents' per-channel std (before every Euler
  step). Groups by future latent frame: near = the first, long = the last, mid = those between
  (with the default 2 future frames: near and long). Reported offline as the action error by
  horizon step, overall and by progress stage (0: before the first gripper anchor, 1: between the
  first and the second, 2: after), and in closed loop (with ``--env``) as the drop in S_k;
  ``future_perturbation.png`` draws both.
- ``attention``: the attention of the action queries over the future keys, with and without
  HPIM's modulation, averaged over layers and heads, on a transit frame (gate label y = 1) and a
  contact frame (y = 0, inside an interaction; y = 1 - c) of a held-out episode, as PNGs.

Small backbone only (the hooks are ``JointWAM.sample(perturb_future=...)`` and
``JointWAM.velocities(modulate=...)``).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from prowam_data.constants import ANCHOR_GRIPPER
from prowam_data.dataset import Dataset
from prowam_env.rollout import rollout
from prowam_model.wam.closed_loop import evaluate_closed_loop, make_env
from prowam_model.wam.data import WAMEpisode, collate, normalizers
from prowam_model.wam.eval import held_out_episodes, trace_episode
from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.model import ProWAM
from prowam_model.wam.policy import ProWAMPolicy
from prowam_model.wam.runs import load_wam_run

ANALYSES = ("failure-stages", "future-perturbation", "attention")


class AnalysisError(ValueError):
    """An analysis that cannot run on this run or these arguments; the message says why."""


def horizon_groups(future_frames: int) -> dict[str, list[int]]:
    """Future latent frames by horizon: near = the first, long = the last, mid = the rest (if any)."""
    if future_frames < 1:
        raise AnalysisError(f"the run has {future_frames} future frames: nothing to perturb")
    if future_frames == 1:
        return {"near": [0]}
    groups = {"near": [0], "long": [future_frames - 1]}
    if future_frames > 2:
        groups = {"near": [0], "mid": list(range(1, future_frames - 1)), "long": [future_frames - 1]}
    return groups


class FutureNoise:
    """Replaces the tokens of future latent frames ``frames`` by N(0, std^2) per channel, seeded."""

    def __init__(self, frames: list[int], tokens_per_frame: int, std: Tensor, seed: int) -> None:
        self.cols = torch.cat([torch.arange(f * tokens_per_frame, (f + 1) * tokens_per_frame) for f in frames])
        self.std = std
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, x_v: Tensor) -> Tensor:  # (B, F, C)
        out = x_v.clone()
        noise = torch.randn(x_v.shape[0], len(self.cols), x_v.shape[2], generator=self.generator)
        out[:, self.cols] = (noise * self.std).to(x_v.dtype)
        return out


def failure_stages(per_episode: list[dict[str, Any]], stage_names: list[str]) -> dict[str, int]:
    """Failed rollouts by the first stage they did not complete (``stage_names`` order)."""
    counts: Counter[str] = Counter()
    for e in per_episode:
        if e["success"]:
            continue
        stages = list(e["stages"])
        failed_at = next((name for name, done in zip(stage_names, stages, strict=True) if not done), "after all")
        counts[failed_at] += 1
    return {name: counts.get(name, 0) for name in [*stage_names, "after all"]}


def progress_stages(dataset: Dataset, episodes: list[int]) -> dict[int, np.ndarray]:
    """Per episode, the progress stage of every frame: gripper anchors started so far (0, 1, 2, ...)."""
    if ANCHOR_GRIPPER not in dataset.meta.features:
        raise AnalysisError(f"{dataset.root}: no {ANCHOR_GRIPPER} feature (run `prowam label-gates` first)")
    out = {}
    for rows in dataset.episodes([ANCHOR_GRIPPER]):
        if rows.episode_index in episodes:
            a = rows.columns[ANCHOR_GRIPPER].reshape(-1) > 0.5
            starts = a & ~np.r_[False, a[:-1]]
            out[rows.episode_index] = np.cumsum(starts)
    return out


def _small(model: ProWAM) -> JointWAM:
    if not isinstance(model.wam, JointWAM):
        raise AnalysisError("the analyses need the small backbone (this run uses Fast-WAM)")
    return model.wam


def _latent_std(episodes: list[WAMEpisode]) -> Tensor:
    x = torch.cat([e.latents.flatten(0, 1) for e in episodes if e.latents is not None])  # (N, C)
    return x.std(0)


def _l1_by_step(abs_err: np.ndarray) -> list[float]:
    return [float(v) for v in np.nanmean(abs_err, axis=(0, 2))]


def future_perturbation(
    run: Path,
    dataset: Path | None = None,
    out: Path | None = None,
    stride: int = 4,
    seed: int = 0,
    env: str | None = None,
    episodes: int = 10,
) -> dict[str, Any]:
    """Action error by horizon (and S_k in closed loop) with each horizon group of futures replaced by noise."""
    config, model, ckpt = load_wam_run(run)
    wam = _small(model)
    cfg = WAMConfig.from_dict(config["model"])
    root = Path(dataset or config["dataset"])
    wanted = [int(i) for i in config["val_episodes"]]
    held, text = held_out_episodes(config, model, root, wanted)
    std = _latent_std(held)
    stages = progress_stages(Dataset(root), wanted)
    _, action_norm = normalizers(config)
    groups = horizon_groups(cfg.future_frames)
    result: dict[str, Any] = {"run": str(Path(run).resolve()), "checkpoint": str(ckpt), "groups": groups,
                              "noise": "N(0, std^2) per latent channel, std over the held-out frames' latents",
                              "offline": {}}  # fmt: skip
    for name, frames in {"none": [], **groups}.items():
        by_stage: dict[int, list[np.ndarray]] = {}
        errs = []
        for ep in held:
            noise = FutureNoise(frames, wam.tokens_per_frame, std, seed) if frames else None
            tr = trace_episode(model, cfg, ep, text, action_norm.inverse, stride, seed, cfg.mean_episode_length,
                               perturb_future=noise)  # fmt: skip
            errs.append(tr.abs_err)
            for k, st in zip(tr.abs_err, stages[ep.base.episode_index][tr.frames], strict=True):
                by_stage.setdefault(int(st), []).append(k[None])
        all_err = np.concatenate(errs)
        result["offline"][name] = {
            "l1": float(np.nanmean(all_err)),
            "l1_by_step": _l1_by_step(all_err),
            "l1_by_stage": {str(s): float(np.nanmean(np.concatenate(v))) for s, v in sorted(by_stage.items())},
        }
    base = result["offline"]["none"]["l1"]
    for name in groups:
        result["offline"][name]["l1_increase"] = result["offline"][name]["l1"] - base
    if env is not None:
        result["closed_loop"] = _closed_loop_groups(run, env, episodes, seed, groups, wam.tokens_per_frame, std)
    out = Path(out or Path(run) / "analysis" / "future-perturbation")
    result["png"] = str(plot_future_perturbation(out / "future_perturbation.png", result))
    return _write(result, out)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grouped_bars(ax: Any, series: dict[str, list[float]], labels: list[str]) -> None:
    """One bar per (label, series), the series side by side within each label."""
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(labels))
    for i, (name, values) in enumerate(series.items()):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=name)
    ax.set_xticks(x, labels)


def plot_future_perturbation(path: Path, result: dict[str, Any]) -> Path:
    """Action L1 by horizon step and by progress stage for each perturbation; S_k too with a closed loop."""
    plt = _pyplot()
    offline = result["offline"]
    closed = result.get("closed_loop")
    fig, axes = plt.subplots(1, 3 if closed else 2, figsize=(14 if closed else 10, 4))
    for name, r in offline.items():
        steps = np.arange(1, len(r["l1_by_step"]) + 1)
        axes[0].plot(steps, r["l1_by_step"], marker="o", ms=3, label=f"futures {name}")
    axes[0].set_xlabel("chunk step")
    axes[0].set_ylabel("held-out action L1")
    axes[0].legend()
    stages = sorted({k for r in offline.values() for k in r["l1_by_stage"]}, key=int)
    _grouped_bars(axes[1], {n: [r["l1_by_stage"].get(k, np.nan) for k in stages] for n, r in offline.items()},
                  [f"stage {k}" for k in stages])  # fmt: skip
    axes[1].set_ylabel("held-out action L1")
    axes[1].set_title("by progress stage (gripper anchors begun)")
    if closed:
        names = list(next(iter(closed.values()))["stage_completion"])
        _grouped_bars(axes[2], {n: [r["stage_completion"][k] for k in names] for n, r in closed.items()}, names)
        axes[2].set_ylim(0.0, 1.25)  # room for the legend above the bars
        axes[2].set_ylabel("cumulative stage completion")
        axes[2].set_title("closed loop")
        axes[2].legend(ncol=len(closed), loc="upper center")
    fig.suptitle("future latents replaced by noise, one horizon group at a time")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_failure_stages(path: Path, result: dict[str, Any]) -> Path:
    """The rollouts that succeeded and the failed ones by the stage where they failed."""
    plt = _pyplot()
    counts = result["failure_stages"]
    labels = ["success", *(k if k != "after all" else "after all stages" for k in counts)]
    values = [round(result["episodes"] * result["success_rate"]), *counts.values()]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(labels, values, color=["tab:green", *["tab:red"] * len(counts)])
    ax.set_xlabel("succeeded, or failed at (the first stage not completed)")
    ax.set_ylabel("rollouts")
    ax.set_title(f"{result['episodes']} rollouts in {result['env']}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _closed_loop_groups(
    run: Path, env_name: str, episodes: int, seed: int, groups: dict[str, list[int]], tokens: int, std: Tensor
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, frames in {"none": [], **groups}.items():
        policy = ProWAMPolicy.from_run(run, seed=seed)
        policy.perturb_future = FutureNoise(frames, tokens, std, seed) if frames else None
        env = make_env(env_name)
        try:
            res = rollout(env.unwrapped, policy, episodes, seed).to_dict()
        finally:
            env.close()
        out[name] = {"success_rate": res["success_rate"], "stage_completion": res["stage_completion"],
                     "failure_stages": failure_stages(res["per_episode"], res["stage_names"])}  # fmt: skip
    for name in groups:
        out[name]["stage_completion_drop"] = {
            k: out["none"]["stage_completion"][k] - v for k, v in out[name]["stage_completion"].items()
        }
    return out


def failure_stage_analysis(
    run: Path, env_name: str, episodes: int, seed: int = 0, out: Path | None = None
) -> dict[str, Any]:
    """Closed-loop rollouts of ``run``; the failed ones counted by the stage where they failed."""
    m = evaluate_closed_loop(run, env_name, episodes, seed, out=(out or Path(run) / "analysis" / "failure-stages"))
    result = {
        "run": m["run"],
        "env": env_name,
        "episodes": m["episodes"],
        "success_rate": m["success_rate"],
        "failure_stages": failure_stages(m["per_episode"], m["stage_names"]),
        "stage_names": m["stage_names"],
    }
    result["png"] = str(plot_failure_stages(Path(m["out"]) / "failure_stages.png", result))
    return _write(result, Path(m["out"]))


@torch.no_grad()
def attention_analysis(
    run: Path, dataset: Path | None = None, out: Path | None = None, episode: int | None = None, seed: int = 0
) -> dict[str, Any]:
    """Action-query -> future-key attention with and without HPIM's modulation, on a transit and a contact
    frame of a held-out episode (``episode``, default the first held-out one): PNGs and their numbers."""
    plt = _pyplot()
    config, model, _ = load_wam_run(run)
    wam = _small(model)
    if wam.hpim is None:
        raise AnalysisError(f"{run}: variant {wam.cfg.variant!r} has no HPIM modulation to compare")
    cfg = wam.cfg
    root = Path(dataset or config["dataset"])
    wanted = [episode] if episode is not None else [int(i) for i in config["val_episodes"]][:1]
    (ep,), text = held_out_episodes(config, model, root, wanted)
    valid = ep.gate_valid.numpy()
    y = ep.gate_target.numpy()
    picks = {}
    for label, value in (("transit", 1.0), ("contact", 0.0)):  # y = 1 - c: c_t = 1 in an interaction
        hits = np.flatnonzero(valid & (y == value))
        if len(hits):
            picks[label] = int(hits[len(hits) // 2])
    out = Path(out or Path(run) / "analysis" / "attention")
    out.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(seed)
    result: dict[str, Any] = {"episode": ep.base.episode_index, "frames": picks, "maps": {}}
    for label, t in picks.items():
        batch = collate([ep], [(0, t)], cfg, text, model.progress, cfg.mean_episode_length)
        z, d, layout, allowed, context, _ = wam.sampling_context(batch)
        x_v = torch.randn(1, layout.future, wam.latents.channels, generator=g)
        x_a = torch.randn(1, cfg.action_horizon, wam.action_dim, generator=g)
        sigma = torch.full((1,), 0.5)  # midway along the flow
        maps = {}
        for mode, modulate in (("with", True), ("without", False)):
            _, _, weights = wam.velocities(context, x_v, x_a, sigma, sigma, layout, allowed, z, d,
                                           return_weights=True, modulate=modulate)  # fmt: skip
            w = torch.stack(weights).mean(dim=(0, 2))[0]  # (L, L): mean over layers and heads
            maps[mode] = w[layout.action_rows, layout.future_cols].numpy()  # (H_a, F)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        vmax = max(float(m.max()) for m in maps.values())
        for ax, (mode, m) in zip(axes, maps.items(), strict=True):
            im = ax.imshow(m, aspect="auto", vmin=0.0, vmax=vmax, cmap="viridis")
            ax.set_title(f"{mode} modulation")
            ax.set_xlabel("future key (frame-major tokens)")
        axes[0].set_ylabel("action query (chunk step)")
        fig.colorbar(im, ax=axes, shrink=0.8)
        fig.suptitle(f"episode {ep.base.episode_index}, frame {t} ({label}, d_t = {float(d[0]):.2f})")
        path = out / f"attention_{label}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        result["maps"][label] = {
            "png": str(path),
            "gate": float(d[0]),
            "future_mass_with": float(maps["with"].sum(1).mean()),
            "future_mass_without": float(maps["without"].sum(1).mean()),
        }
    return _write(result, out)


def _write(result: dict[str, Any], out: Path) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "analysis.json").write_text(json.dumps(result, indent=2) + "\n")
    result["out"] = str(out)
    return result
