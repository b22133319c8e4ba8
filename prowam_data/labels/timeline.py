"""Per-episode PNG timeline of the gate labels: signals, cues, c_t, y^g, invalid spans."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prowam_data.labels.gates import EpisodeLabels, true_runs


def plot_timeline(
    path: Path,
    title: str,
    fps: int,
    labels: EpisodeLabels,
    gripper: np.ndarray | None,
    ee_z: np.ndarray | None,
    ee_speed: np.ndarray | None,
    height_band: tuple[float, float] | None,
) -> Path:
    """Write one episode's timeline to ``path`` (PNG) and return it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(labels.valid)
    t = np.arange(n) / fps
    fig, axes = plt.subplots(5, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
    fig.suptitle(title, fontsize=10)
    ax_g, ax_z, ax_v, ax_e, ax_c = axes
    if gripper is not None:
        for a in range(gripper.shape[1]):
            ax_g.plot(t, gripper[:, a], label=f"arm {a}")
        ax_g.legend(loc="upper right", fontsize=7)
    ax_g.set_ylabel("gripper")
    if ee_z is not None:
        for a in range(ee_z.shape[1]):
            ax_z.plot(t, ee_z[:, a])
        if height_band is not None:
            ax_z.axhspan(*height_band, color="tab:orange", alpha=0.2, label="height band")
            ax_z.legend(loc="upper right", fontsize=7)
    ax_z.set_ylabel("EE z (m)")
    if ee_speed is not None:
        for a in range(ee_speed.shape[1]):
            ax_v.plot(t, ee_speed[:, a])
    ax_v.set_ylabel("EE speed (m/s)")
    for row, (name, cue) in enumerate(
        (
            ("gripper e^g", labels.anchor_gripper),
            ("height e^h", labels.anchor_height),
            ("motion e^m", labels.anchor_motion),
        )
    ):
        idx = np.flatnonzero(cue)
        ax_e.scatter(t[idx], np.full(len(idx), row), marker="|", s=200, label=name)
    ax_e.set_yticks([0, 1, 2], ["e^g", "e^h", "e^m"])
    ax_e.set_ylim(-0.5, 2.5)
    ax_e.set_ylabel("anchors")
    ax_c.step(t, labels.interaction.astype(float), where="mid", label="c_t")
    ax_c.step(t, labels.gate_target, where="mid", linestyle="--", label="y^g = 1 - c")
    ax_c.set_ylim(-0.1, 1.1)
    ax_c.set_ylabel("labels")
    ax_c.set_xlabel("time (s)")
    ax_c.legend(loc="upper right", fontsize=7)
    for start, stop in true_runs(~labels.valid):
        for ax in axes:
            ax.axvspan(start / fps, stop / fps, color="grey", alpha=0.3, lw=0)
    if labels.invalid_reason:
        ax_c.text(0.01, 0.5, f"invalid: {labels.invalid_reason}", transform=ax_c.transAxes, fontsize=8, color="red")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
