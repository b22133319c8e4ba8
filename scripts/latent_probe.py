"""What the WAM's frozen latent carries: probes from the current-frame latent tokens to the cube's and
the plate's position on the table, which the generator knows (``ground_truth.json``).

For every frame before the gripper closes (the cube still rests where the scene put it), the
probe reads the frame's latent tokens (all of them, flattened) and predicts the cube centre and
the plate centre (x, y, metres). It is fitted on the stage-2 run's training episodes and scored
on its held-out episodes as the mean absolute error in millimetres, for the parameter-free
``pooled_pixels`` latent and for the run's own latent (the trained autoencoder), next to the
error of predicting the training mean. Two probes: ridge regression (linear, strength chosen by
leave-episodes-out cross-validation) and a small MLP (one hidden layer of 256)::

    .venv/bin/python scripts/latent_probe.py runs/sample/dataset --run runs/sample/wam \\
        --ground-truth sample_data/ground_truth.json
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def episode_targets(dataset: Path, ground_truth: Path) -> dict[int, tuple[np.ndarray, int]]:
    """Per dataset episode: (cube xy, plate xy) as (4,) and the number of frames before the gripper closes."""
    meta = json.loads((dataset / "meta" / "prowam.json").read_text())
    gt = {e["name"]: e for e in json.loads(ground_truth.read_text())["episodes"]}
    out = {}
    for ep in meta["ingest"]["episodes"]:
        name = re.sub(r"\.(mcap|bag)$", "", Path(ep["source"]).name)
        if name not in gt:
            raise SystemExit(f"{ground_truth}: no ground truth for {name} (dataset episode {ep['episode_index']})")
        g = gt[name]
        fps = ep["sync"]["fps"]
        start_s = (ep["start_t_ns"] - g["start_t_ns"]) * 1e-9
        before = max(1, int(np.floor((g["gripper_close_t_s"] - start_s) * fps)))
        out[int(ep["episode_index"])] = (np.r_[g["cube_position"][:2], g["plate_position"][:2]], before)
    return out


def features(encoder, frames: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        x = frames.float()[:, None] / 255.0
        return torch.cat([encoder.encode(x[i : i + 256])[:, 0].flatten(1) for i in range(0, len(x), 256)]).numpy()


def probe_errors(xtr: np.ndarray, ytr: np.ndarray, gtr: np.ndarray, xte: np.ndarray, yte: np.ndarray) -> dict:
    from sklearn.linear_model import Ridge
    from sklearn.model_selection import GridSearchCV, GroupKFold
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    out = {"mean": np.abs(yte - ytr.mean(0)).mean(0)}
    ridge = GridSearchCV(
        make_pipeline(StandardScaler(), Ridge()),
        {"ridge__alpha": np.logspace(-1, 5, 7)},
        cv=GroupKFold(n_splits=min(5, len(np.unique(gtr)))),
        scoring="neg_mean_absolute_error",
    ).fit(xtr, ytr, groups=gtr)
    out["ridge"] = np.abs(ridge.predict(xte) - yte).mean(0)
    mlp = make_pipeline(
        StandardScaler(),
        MLPRegressor(hidden_layer_sizes=(256,), alpha=1e-2, max_iter=500, early_stopping=True, random_state=0),
    )
    out["mlp"] = np.abs(mlp.fit(xtr, ytr).predict(xte) - yte).mean(0)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--run", type=Path, required=True, help="a stage-2 run (its latent and its split)")
    p.add_argument("--ground-truth", type=Path, default=REPO / "sample_data" / "ground_truth.json")
    p.add_argument("--stride", type=int, default=2, help="every K-th frame before the grasp")
    args = p.parse_args(argv)

    from prowam_model.episodes import load_episodes
    from prowam_model.wam.joint_wam import WAMConfig
    from prowam_model.wam.latents import PooledPixelLatents
    from prowam_model.wam.runs import load_wam_run

    config, model, _ = load_wam_run(args.run)
    cfg = WAMConfig.from_dict(config["model"])
    targets = episode_targets(args.dataset, args.ground_truth)
    episodes = load_episodes(args.dataset, config["image_key"], cfg.image_size)
    encoders = {
        "pooled_pixels (16 x 16, patch 4)": PooledPixelLatents(16, 4),
        f"run latent ({cfg.latent})": model.wam.latents,
    }
    split = {"train": set(config["train_episodes"]), "val": set(config["val_episodes"])}
    rows = []
    for name, enc in encoders.items():
        data: dict[str, list] = {k: [] for k in ("xtr", "ytr", "gtr", "xte", "yte")}
        for ep in episodes:
            y, before = targets[ep.episode_index]
            idx = torch.arange(0, min(before, ep.length), args.stride)
            x = features(enc, ep.images[idx])
            part = "tr" if ep.episode_index in split["train"] else "te" if ep.episode_index in split["val"] else None
            if part is None:
                continue
            data[f"x{part}"].append(x)
            data[f"y{part}"].append(np.repeat(y[None] * 1000.0, len(x), axis=0))  # mm
            if part == "tr":
                data["gtr"].append(np.full(len(x), ep.episode_index))
        arrays = {k: np.concatenate(v) for k, v in data.items()}
        err = probe_errors(arrays["xtr"], arrays["ytr"], arrays["gtr"], arrays["xte"], arrays["yte"])
        rows.append((name, arrays["xtr"].shape[1], err))
    n_tr, n_te = len(split["train"]), len(split["val"])
    print(f"\nprobe to positions on the table, MAE in mm over held-out frames before the grasp "
          f"({n_tr} training / {n_te} held-out episodes)")  # fmt: skip
    print("| latent | values | probe | cube x | cube y | plate x | plate y |")
    print("|---|---|---|---|---|---|---|")
    for name, dims, err in rows:
        for probe in ("mean", "ridge", "mlp"):
            e = err[probe]
            label = "training mean" if probe == "mean" else probe
            print(f"| {name} | {dims} | {label} | {e[0]:.1f} | {e[1]:.1f} | {e[2]:.1f} | {e[3]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
