"""Does a stage-2 policy read its image? Swap it and see where the predicted chunk goes.

For pairs of consecutive training episodes (A, B) of a stage-2 run, at frame ``--frame`` of
both, the WAM samples an action chunk three times: with A's whole context, with A's context but
B's frozen image latents, and with B's whole context. Each chunk's last joint target is mapped
to the Panda's TCP by forward kinematics. A policy that localises the cube from the image moves
its prediction most of the way from A's towards B's when it gets B's image; one that recognises
the episode from its state, progress tokens or instruction barely moves it::

    .venv/bin/python scripts/image_swap_probe.py runs/sample/wam runs/sample/dataset --frame 20

Prints one line per pair (TCP x, y in mm) and the mean shift against the mean A-to-B distance.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from prowam_env.world import fk_tcp, load_panda
    from prowam_model.wam.data import cache_latents, collate, normalizers, prepare
    from prowam_model.wam.joint_wam import WAMConfig
    from prowam_model.wam.runs import load_wam_run

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a stage-2 run (prowam train --stage wam)")
    ap.add_argument("dataset", type=Path, help="the dataset it was trained on")
    ap.add_argument("--frame", type=int, default=20, help="frame index of the chunk's start")
    ap.add_argument("--pairs", type=int, default=5)
    args = ap.parse_args(argv)
    config, model, _ = load_wam_run(args.run)
    cfg = WAMConfig.from_dict(config["model"])
    data, text = prepare(args.dataset, config["progress_config"], model.progress)
    _, action_norm = normalizers(config)
    panda, panda_data = load_panda()
    train = set(config["train_episodes"])
    episodes = [e for e in data.episodes if e.base.episode_index in train][: args.pairs + 1]
    if len(episodes) < 2:
        print(f"{args.run}: needs at least 2 training episodes, found {len(episodes)}", file=sys.stderr)
        return 1
    cache_latents(args.dataset, data, episodes, model.wam)

    def tcp_mm(chunk: torch.Tensor) -> np.ndarray:
        q = action_norm.inverse(chunk.numpy())[-1]  # the chunk's last action: 7 joints, gripper width
        return fk_tcp(panda, panda_data, np.r_[q[:7], 0.04, 0.04]).translation[:2] * 1000

    shifts, gaps = [], []
    for a, b in zip(episodes[:-1], episodes[1:], strict=True):
        batch_a = collate([a], [(0, args.frame)], cfg, text, model.progress, cfg.mean_episode_length)
        batch_b = collate([b], [(0, args.frame)], cfg, text, model.progress, cfg.mean_episode_length)
        swapped = collate([a], [(0, args.frame)], cfg, text, model.progress, cfg.mean_episode_length)
        swapped.latents = batch_b.latents.clone()  # B's image, A's state, progress and instruction
        pred = []
        for batch in (batch_a, swapped, batch_b):
            with torch.no_grad():
                x, _, _ = model.wam.sample(batch, generator=torch.Generator().manual_seed(0))
            pred.append(tcp_mm(x[0]))
        shifts.append(float(np.linalg.norm(pred[1] - pred[0])))
        gaps.append(float(np.linalg.norm(pred[2] - pred[0])))
        print(
            f"episodes {a.base.episode_index} / {b.base.episode_index}: A {pred[0].round(0)}  "
            f"A with B's image {pred[1].round(0)}  B {pred[2].round(0)}  (shift {shifts[-1]:.0f} of {gaps[-1]:.0f} mm)"
        )
    mean_shift, mean_gap = np.mean(shifts), np.mean(gaps)
    print(f"mean shift with the other episode's image {mean_shift:.1f} mm of a mean A-to-B gap {mean_gap:.1f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
