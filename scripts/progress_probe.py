"""Does Z_t know the task stage? A linear probe on SS-DTPE's progress tokens, on the sample.

Trains SS-DTPE three times on the labeled sample dataset with the same settings, the
paper's Mamba aggregator, the ``none`` aggregator (no recurrence) and the
``time_only`` variant (evidence = normalised time only), then fits a multinomial
logistic-regression probe on Z_t (mean over the progress tokens) of the training
episodes to the generator's ground-truth stage (approach, grasp, transport, place,
retreat) and reports its accuracy on the held-out episodes, next to the same probe on
time: t / mean training length (online) and r_t = t / (T - 1) (needs the episode's
length), and, for reference, on hand-made causal features of a_{t-1} (``input_features``:
the gripper latch and the motion; nothing learned). Every probe is reported at C = 1 and
at the L2 strength picked by leave-one-training-episode-out cross-validation (held-out
episodes never pick it).
Per held-out episode it also prints how far Z_t moves when the last action dimension (the
sample's gripper command) is held at its first value, next to Z_t's spread over the episode:
on the earlier 10-episode sample, whether a run read the gripper decided its probe (README,
"What stage 1 learns"; docs/stage1_probe_history.md).

The sample has 40 episodes, so the config's split holds out 8 (about 860 frames).
``--folds 5`` retrains everything on 5 splits (32 training episodes each) that hold out
every episode once and pools the held-out frames (4281). About 4 to 5 minutes per training
here; ``--fold K`` runs one fold, so folds can train in parallel processes (then run
without ``--fold`` to pool).

    .venv/bin/python scripts/progress_probe.py runs/sample/dataset --out runs/probe
    .venv/bin/python scripts/progress_probe.py runs/sample/dataset --out runs/probe_cv --folds 5

``--plans TASK`` skips the dataset and the training: the two time probes alone, on the stages of
the generator's plans (how far time tells the stage in a task, e.g. the round trip's):

    .venv/bin/python scripts/progress_probe.py - --plans roundtrip --episodes 100 --out runs/probe_time

Another generated dataset (``sample_data/generate.py --seed 7 --episodes 100``, ingested and
labeled like the sample) gives a development split that the sample never sees:

    .venv/bin/python scripts/progress_probe.py DEV/dataset --ground-truth DEV/gen/ground_truth.json \
        --train-episodes 0-7 --only mamba --seed 1 --out runs/probe_dev_s1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from prowam_model.episodes import EpisodeData
    from prowam_model.progress.ss_dtpe import SSDTPEConfig
    from prowam_model.progress.train import TrainConfig

os.environ.setdefault("TQDM_DISABLE", "1")

REPO = Path(__file__).resolve().parents[1]


def stage_labels(
    dataset: Path, ground_truth: Path = REPO / "sample_data" / "ground_truth.json"
) -> dict[int, np.ndarray]:
    """Ground-truth stage index per frame of each episode, from the generator's ground_truth.json (stage
    names in their order of appearance: approach, grasp, transport, place, retreat on the sample;
    approach_1 ... retreat_2, rest on the multi-step tasks)."""
    gt = json.loads(ground_truth.read_text())
    meta = json.loads((dataset / "meta" / "prowam.json").read_text())["ingest"]["episodes"]
    names = list(dict.fromkeys(seg["stage"] for g in gt["episodes"] for seg in g["stages"]))  # in order
    by_name = {g["name"]: g for g in gt["episodes"]}
    out = {}
    for k, ep in enumerate(meta):
        name = Path(ep["source"]).name.split(".")[0]  # episode_000.mcap, .bag or a rosbag2 dir
        if name not in by_name:
            raise SystemExit(f"{dataset}: episode {k} ({ep['source']}) has no ground truth in {ground_truth}")
        gt_ep = by_name[name]
        t_rel = (ep["start_t_ns"] + np.arange(ep["frames"]) * 1e9 / ep["sync"]["fps"] - gt_ep["start_t_ns"]) / 1e9
        labels = np.zeros(ep["frames"], dtype=np.int64)
        for seg in gt_ep["stages"]:
            labels[(t_rel >= seg["start_s"]) & (t_rel < seg["end_s"] + 1e-9)] = names.index(seg["stage"])
        out[k] = labels
    return out


PROBE_C = (1e-3, 1e-2, 1e-1, 1.0, 10.0)  # candidate inverse L2 strengths, chosen per feature by episode CV


def probe_accuracy(
    x_train: np.ndarray,
    y_train: np.ndarray,
    groups: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    folds: int = 0,
) -> tuple[int, int]:
    """(correct at C = 1, correct at the C picked by leave-one-training-episode-out CV) on the test frames.

    Standardised multinomial logistic regression. The CV only sees training episodes
    (``groups`` = their episode index), so the held-out episodes never choose the probe;
    ``folds`` > 0 groups them into that many folds instead of one per episode (many episodes).
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GridSearchCV, GroupKFold, LeaveOneGroupOut
    from sklearn.pipeline import Pipeline, make_pipeline
    from sklearn.preprocessing import StandardScaler

    def probe() -> Pipeline:
        return make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))

    fixed = probe().fit(x_train, y_train)
    cv = GroupKFold(n_splits=folds) if folds else LeaveOneGroupOut()
    search = GridSearchCV(probe(), {"logisticregression__C": list(PROBE_C)}, cv=cv)
    search.fit(x_train, y_train, groups=groups)
    return int((fixed.predict(x_test) == y_test).sum()), int((search.predict(x_test) == y_test).sum())


VARIANTS = {  # label -> (run folder, config change); every other setting is the same
    "Z_t of SS-DTPE (mamba)": ("mamba", {}),
    "Z_t of none aggregator": ("none", {"aggregator": "none"}),
    "Z_t of time-only": ("time_only", {"inputs": "time_only"}),
}
TIME_FEATURES = ("time t / mean train length", "normalised time r_t = t/(T-1)")
INPUT_FEATURES = "a_{t-1} + latch + motion + t/mean"  # input_features(): a reference, nothing learned
BASELINES = (*TIME_FEATURES, INPUT_FEATURES)


def folds_of(episodes: list[int], k: int) -> list[list[int]]:
    """``k`` held-out sets covering every episode once (consecutive indices, sizes differ by at most 1)."""
    return [[int(e) for e in part] for part in np.array_split(sorted(episodes), k)]


def input_features(prev_action: np.ndarray, mean_length: float) -> np.ndarray:
    """Hand-made causal features of the non-image inputs, (T, A) -> (T, 3A + 3): how far a linear
    reader of a_{t-1} gets without learning anything.

    ``prev_action`` is the episode's normalised a_{t-1} (row 0, the start token's row, is
    replaced by row 1); its last dimension is the sample's gripper command, closed where it
    is below the dataset mean (0). Per frame t: a_{t-1}; t / mean_length; whether the gripper
    has been closed at some frame <= t, and whether it has opened again since; and the motion
    a_{t-1} - a_{t-2} and a_{t-1} - a_{t-4} (0 where the frame is missing). Row t reads
    rows <= t only.
    """
    a = np.array(prev_action, dtype=np.float64)  # (T, A)
    if len(a) > 1:
        a[0] = a[1]
    closed = a[:, -1] < 0.0
    closed_before = np.maximum.accumulate(closed)
    reopened = np.maximum.accumulate(closed_before & ~closed)
    motion = [np.zeros_like(a) for _ in (1, 3)]
    for m, lag in zip(motion, (1, 3), strict=True):
        m[lag:] = a[lag:] - a[:-lag]
    t = np.arange(len(a), dtype=np.float64)[:, None] / mean_length
    return np.hstack([a, t, closed_before[:, None], reopened[:, None], *motion])


def hold_last_action(ep: EpisodeData) -> EpisodeData:
    """``ep`` with the last action dimension of a_{t-1} (the sample's gripper command) held at its t = 1 value."""
    prev = ep.prev_action.clone()  # row 0 is the start token's (unused) zero row
    prev[:, -1] = prev[min(1, len(prev) - 1), -1]
    return dataclasses.replace(ep, prev_action=prev)


def run_fold(
    dataset: Path,
    out: Path,
    model_cfg: SSDTPEConfig,
    train_cfg: TrainConfig,
    stages: dict[int, np.ndarray],
    variants: tuple[str, ...] = tuple(VARIANTS),
) -> dict:
    """Train the variants (unless already trained in ``out``) and probe them on this split."""
    from prowam_model.episodes import load_episodes
    from prowam_model.progress.eval import progress_metrics, rollout
    from prowam_model.progress.model import load_progress_run, task_text
    from prowam_model.progress.train import train_progress
    from prowam_model.text import text_encoder_for

    counts: dict[str, tuple[int, int]] = {}
    spearman: dict[str, float] = {}
    held_shift: dict[str, list[float]] = {}  # per held-out episode: mean |Z_t - Z_t(gripper held)|, Z_t's spread
    episodes = load_episodes(dataset, train_cfg.image_key or None, tuple(model_cfg.image_size))  # same for all
    for label in variants:
        folder, change = VARIANTS[label]
        run = out / folder
        if not (run / "checkpoints" / "last").exists():
            train_progress(dataset, run, dataclasses.replace(model_cfg, **change), train_cfg)
        config, model, _ = load_progress_run(run)
        text = task_text(text_encoder_for(config), episodes, dataset)
        roll = {r.episode_index: r for r in rollout(model, episodes, text)}
        train_ids, val_ids = config["train_episodes"], config["val_episodes"]
        groups = np.concatenate([np.full(len(stages[e]), e) for e in train_ids])
        y_tr = np.concatenate([stages[e] for e in train_ids])
        y_te = np.concatenate([stages[e] for e in val_ids])
        z_tr = np.concatenate([roll[e].z for e in train_ids])
        z_te = np.concatenate([roll[e].z for e in val_ids])
        counts[label] = probe_accuracy(z_tr, y_tr, groups, z_te, y_te)
        spearman[label] = float(np.mean([progress_metrics(roll[e])["spearman"] for e in val_ids]))
        held = rollout(model, [hold_last_action(e) for e in episodes if e.episode_index in val_ids], text)
        held_shift[label] = [float(np.abs(roll[h.episode_index].z - h.z).mean()) for h in held]
        held_shift[label + " spread"] = [float(roll[h.episode_index].z.std(0).mean()) for h in held]
        if label == variants[0]:
            # online time t / mean training length (what the time-only variant sees), and r_t = t / (T - 1),
            # which needs the episode's length T (unknown online): the stronger, privileged baseline;
            # and hand-made causal features of a_{t-1} (gripper latch, motion), for reference
            mean_len = float(np.mean([len(stages[e]) for e in train_ids]))
            online = {e: np.arange(len(stages[e]))[:, None] / mean_len for e in stages}
            privileged = {e: np.linspace(0.0, 1.0, len(stages[e]))[:, None] for e in stages}
            inputs = {e.episode_index: input_features(e.prev_action.numpy(), mean_len) for e in episodes}
            for name, feature in zip(BASELINES, (online, privileged, inputs), strict=True):
                x_tr = np.concatenate([feature[e] for e in train_ids])
                x_te = np.concatenate([feature[e] for e in val_ids])
                counts[name] = probe_accuracy(x_tr, y_tr, groups, x_te, y_te)
    return {
        "val_episodes": val_ids,
        "frames": int(len(y_te)),
        "correct": counts,
        "spearman": spearman,
        "last_action_held_shift": held_shift,
    }


def plan_stage_labels(task: str, episodes: int, seed: int) -> dict[int, np.ndarray]:
    """Ground-truth stage index per 15 fps frame of the generator's episodes 0..N-1 of ``task``
    (``pickplace`` or a multi-step task), from their plans alone: nothing rendered or ingested."""
    import importlib.util

    from prowam_env.world import DT, FPS, load_panda

    spec = importlib.util.spec_from_file_location("prowam_probe_generate", REPO / "sample_data" / "generate.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = gen
    spec.loader.exec_module(gen)
    model, data = load_panda()
    out = {}
    for i in range(episodes):
        ep = gen.plan_episode(model, data, i, seed) if task == "pickplace" else gen.plan_task_episode(
            model, data, task, i, seed)  # fmt: skip
        t_s = np.arange(int(ep.n_ticks * DT * FPS) + 1) / FPS
        labels = np.zeros(len(t_s), dtype=np.int64)
        for k, (_, a, b) in enumerate(ep.stages):
            labels[(t_s >= a * DT) & (t_s < b * DT + 1e-9)] = k
        out[i] = labels
    return out


def time_probe(stages: dict[int, np.ndarray], val_fraction: float, seed: int) -> dict[str, float]:
    """Held-out stage accuracy (C = 1, C by 5-fold episode CV) of the probe on t / mean training length
    and on r_t."""
    ids = sorted(stages)
    val = sorted(np.random.default_rng(seed).permutation(ids)[: max(1, round(val_fraction * len(ids)))].tolist())
    train = [e for e in ids if e not in val]
    mean_len = float(np.mean([len(stages[e]) for e in train]))
    online = {e: np.arange(len(stages[e]))[:, None] / mean_len for e in ids}
    privileged = {e: np.linspace(0.0, 1.0, len(stages[e]))[:, None] for e in ids}
    groups = np.concatenate([np.full(len(stages[e]), e) for e in train])
    y_tr = np.concatenate([stages[e] for e in train])
    y_te = np.concatenate([stages[e] for e in val])
    result = {"frames": int(len(y_te)), "held_out": val}
    for name, feature in zip(TIME_FEATURES, (online, privileged), strict=True):
        fixed, cv = probe_accuracy(np.concatenate([feature[e] for e in train]), y_tr, groups,
                                   np.concatenate([feature[e] for e in val]), y_te, folds=5)  # fmt: skip
        result[name] = {"C=1": fixed / len(y_te), "C_by_cv": cv / len(y_te)}
    return result


def main() -> int:
    from prowam_model.episodes import load_episodes
    from prowam_model.progress.train import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, default=Path("runs/probe"))
    ap.add_argument("--config", type=Path, help="training config (default: the CPU preset)")
    ap.add_argument("--steps", type=int)
    ap.add_argument(
        "--folds", type=int, default=0, help="K-fold over episodes (each held out once); 0 = the config's split"
    )
    ap.add_argument("--fold", type=int, help="only this fold (0-based), e.g. to train folds in parallel processes")
    ap.add_argument(
        "--ground-truth",
        type=Path,
        default=REPO / "sample_data" / "ground_truth.json",
        help="the generator's ground_truth.json of DATASET (default: the committed sample's)",
    )
    ap.add_argument(
        "--train-episodes", help="one split instead of folds: train on these (e.g. 0-7), hold out all others"
    )
    ap.add_argument("--seed", type=int, help="training seed (default: the config's)")
    ap.add_argument("--only", choices=sorted(v for v, _ in VARIANTS.values()), nargs="+", help="train only these")
    ap.add_argument(
        "--plans",
        choices=("pickplace", "roundtrip", "stack"),
        help="no dataset, no training: the time probes alone on the generator's plans of this task (DATASET is "
        "ignored; --episodes of them under --seed, 20%% held out)",
    )
    ap.add_argument("--episodes", type=int, default=100, help="with --plans: how many generator episodes")
    args = ap.parse_args()
    if args.plans:
        seed = 0 if args.seed is None else args.seed
        res = time_probe(plan_stage_labels(args.plans, args.episodes, seed), 0.2, seed)
        print(f"{args.plans}: {args.episodes} generator episodes (seed {seed}), {res['frames']} held-out frames")
        for name in TIME_FEATURES:
            print(f"  probe on {name:<32} C = 1 {res[name]['C=1']:.3f}   C by CV {res[name]['C_by_cv']:.3f}")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"time_probe_{args.plans}.json").write_text(json.dumps(res, indent=2) + "\n")
        return 0
    stages = stage_labels(args.dataset, args.ground_truth)
    model_cfg, train_cfg = load_config(args.config)
    if args.steps:
        train_cfg = dataclasses.replace(train_cfg, steps=args.steps)
    if args.seed is not None:
        train_cfg = dataclasses.replace(train_cfg, seed=args.seed)
    variants = tuple(label for label, (folder, _) in VARIANTS.items() if not args.only or folder in args.only)
    if args.folds == 1 or args.folds < 0 or (args.fold is not None and not 0 <= args.fold < args.folds):
        ap.error(f"--folds {args.folds} --fold {args.fold}: need folds >= 2 and 0 <= fold < folds")
    ids = [e.episode_index for e in load_episodes(args.dataset, None, (8, 8))]
    if args.train_episodes:
        first, _, last = args.train_episodes.partition("-")
        train_ids = set(range(int(first), int(last or first) + 1))
        if not train_ids < set(ids):
            ap.error(
                f"--train-episodes {args.train_episodes}: need a proper subset of the episodes {min(ids)}-{max(ids)}"
            )
        train_cfg = dataclasses.replace(train_cfg, val_episodes=tuple(sorted(set(ids) - train_ids)))
        splits = {None: list(train_cfg.val_episodes)}
    elif args.folds:
        splits = {k: held for k, held in enumerate(folds_of(ids, args.folds)) if args.fold in (None, k)}
    else:
        splits = {None: list(train_cfg.val_episodes)}
    results = []
    for k, held in splits.items():
        cfg = dataclasses.replace(train_cfg, val_episodes=tuple(held)) if k is not None else train_cfg
        out = args.out / f"fold{k}" if k is not None else args.out
        res = run_fold(args.dataset, out, model_cfg, cfg, stages, variants)
        print(f"fold {k}: held-out episodes {res['val_episodes']} ({res['frames']} frames)", flush=True)
        for label in variants:
            shift, spread = (res["last_action_held_shift"][label + x] for x in ("", " spread"))
            print(
                f"  {label}: |Z_t change| with the last action dim held {np.round(shift, 4).tolist()}"
                f" (std of Z_t over the episode {np.round(spread, 2).tolist()})"
            )
        results.append(res)
    frames = sum(r["frames"] for r in results)
    table = {}
    print(f"{'linear probe on':<34} {'C = 1':>7} {'C by CV':>8}   held-out stage accuracy over {frames} frames")
    for label in (*variants, *BASELINES):
        fixed, cv = (sum(r["correct"][label][i] for r in results) / frames for i in (0, 1))
        table[label] = {"C=1": fixed, "C_by_cv": cv}
        print(f"{label:<34} {fixed:7.3f} {cv:8.3f}")
    print(
        "mean held-out Spearman of s_t with time: "
        + ", ".join(
            f"{label.removeprefix('Z_t of ')} {np.mean([r['spearman'][label] for r in results]):.3f}"
            for label in variants
        )
    )
    suffix = f"_fold{args.fold}" if args.fold is not None else ""
    report = {"frames": frames, "accuracy": table, "folds": results}
    (args.out / f"probe{suffix}.json").write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
