"""Does Z_t know the task stage? A linear probe on SS-DTPE's progress tokens, on the sample.

Trains SS-DTPE three times on the labeled sample dataset with the same settings, the
paper's Mamba aggregator, the ``none`` aggregator (no recurrence) and the
``time_only`` variant (evidence = normalised time only), then fits a multinomial
logistic-regression probe on Z_t (mean over the progress tokens) of the training
episodes to the generator's ground-truth stage (approach, grasp, transport, place,
retreat) and reports its accuracy on the held-out episodes, next to the same probe on
normalised time r_t = t / (T - 1). Prints the table; takes a few minutes per variant.

    .venv/bin/python scripts/progress_probe.py runs/sample/dataset --out runs/probe
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("TQDM_DISABLE", "1")

REPO = Path(__file__).resolve().parents[1]


def stage_labels(dataset: Path) -> dict[int, np.ndarray]:
    """Ground-truth stage index per frame of each episode, from sample_data/ground_truth.json."""
    gt = json.loads((REPO / "sample_data" / "ground_truth.json").read_text())
    meta = json.loads((dataset / "meta" / "prowam.json").read_text())["ingest"]["episodes"]
    names = ["approach", "grasp", "transport", "place", "retreat"]
    out = {}
    for k, (ep, gt_ep) in enumerate(zip(meta, gt["episodes"], strict=True)):
        t_rel = (ep["start_t_ns"] + np.arange(ep["frames"]) * 1e9 / ep["sync"]["fps"] - gt_ep["start_t_ns"]) / 1e9
        labels = np.zeros(ep["frames"], dtype=np.int64)
        for seg in gt_ep["stages"]:
            labels[(t_rel >= seg["start_s"]) & (t_rel < seg["end_s"] + 1e-9)] = names.index(seg["stage"])
        out[k] = labels
    return out


def probe_accuracy(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> float:
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))
    clf.fit(x_train, y_train)
    return float(clf.score(x_test, y_test))


def main() -> int:
    sys.path.insert(0, str(REPO))
    from prowam_model.data import load_episodes
    from prowam_model.eval_progress import _text_encoder, load_run, rollout
    from prowam_model.train_progress import load_config, task_text, train_progress

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, default=Path("runs/probe"))
    ap.add_argument("--config", type=Path, help="training config (default: the CPU preset)")
    ap.add_argument("--steps", type=int)
    args = ap.parse_args()
    stages = stage_labels(args.dataset)
    model_cfg, train_cfg = load_config(args.config)
    if args.steps:
        train_cfg = dataclasses.replace(train_cfg, steps=args.steps)
    variants = {  # label -> (run folder, config change)
        "SS-DTPE (mamba)": ("mamba", {}),
        "none aggregator": ("none", {"aggregator": "none"}),
        "time-only": ("time_only", {"inputs": "time_only"}),
    }
    rows = []
    r_feats: dict[str, np.ndarray] = {}
    for name, (folder, change) in variants.items():
        run = args.out / folder
        if not (run / "checkpoints" / "last").exists():
            train_progress(args.dataset, run, dataclasses.replace(model_cfg, **change), train_cfg)
        config, model, _ = load_run(run)
        episodes = load_episodes(args.dataset, config.get("image_key") or None, tuple(model.encoder.cfg.image_size))
        text = task_text(_text_encoder(config), episodes, args.dataset)
        roll = {r.episode_index: r for r in rollout(model, episodes, text)}
        train_ids, val_ids = config["train_episodes"], config["val_episodes"]
        x_tr = np.concatenate([roll[e].z for e in train_ids])
        y_tr = np.concatenate([stages[e] for e in train_ids])
        x_te = np.concatenate([roll[e].z for e in val_ids])
        y_te = np.concatenate([stages[e] for e in val_ids])
        rows.append((f"Z_t of {name}", probe_accuracy(x_tr, y_tr, x_te, y_te)))
        if not r_feats:
            # online time t / mean training length (what the time-only variant sees), and r_t = t / (T - 1),
            # which needs the episode's length T (unknown online): the stronger, privileged baseline
            mean_len = float(np.mean([len(stages[e]) for e in train_ids]))
            for label, f in (
                ("time t / mean train length", lambda n, m=mean_len: np.arange(n) / m),
                ("normalised time r_t = t/(T-1)", lambda n: np.linspace(0, 1, n)),
            ):
                r_feats["train"] = np.concatenate([f(len(stages[e])) for e in train_ids])[:, None]
                r_feats["test"] = np.concatenate([f(len(stages[e])) for e in val_ids])[:, None]
                rows.append((label, probe_accuracy(r_feats["train"], y_tr, r_feats["test"], y_te)))
            spearman = np.mean(
                [
                    np.corrcoef(np.argsort(np.argsort(roll[e].s_hat)), np.arange(len(roll[e].s_hat)))[0, 1]
                    for e in val_ids
                ]
            )
            print(f"held-out episodes {val_ids}; mean Spearman of s_t with time (mamba): {spearman:.3f}")
    print(f"{'linear probe on':<34} held-out stage accuracy")
    for label, acc in rows:
        print(f"{label:<34} {acc:.3f}")
    (args.out / "probe.json").write_text(json.dumps(dict(rows), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
