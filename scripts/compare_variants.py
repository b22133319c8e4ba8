"""Train and evaluate the stage-2 variants side by side on one dataset and one stage-1 run.

For each variant (default: prowam, no_hpim, action_only) it trains the WAM with the same
config, seed and steps on the frozen SS-DTPE of ``--progress``, evaluates it offline on the
held-out episodes and closed loop in ``--env``, and prints one table (also written as
``OUT/comparison.json``)::

    .venv/bin/python scripts/compare_variants.py runs/sample/dataset --progress runs/sample/progress \\
        --out runs/sample/variants --episodes 10

About 10 minutes per variant on 2 CPU cores with the default config (configs/wam_cpu.toml).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--progress", type=Path, required=True, help="the stage-1 run (frozen SS-DTPE)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", type=Path, default=REPO / "configs" / "wam_cpu.toml")
    p.add_argument("--variants", default="prowam,no_hpim,action_only")
    p.add_argument("--steps", type=int, help="override [train] steps")
    p.add_argument("--env", default="prowam/PickPlace-v0")
    p.add_argument("--episodes", type=int, default=10, help="closed-loop rollouts per variant (0: skip)")
    p.add_argument("--seed", type=int, default=1000, help="first env reset seed (the sample used seeds 0..9)")
    p.add_argument("--reuse", action="store_true", help="keep runs that already finished")
    args = p.parse_args(argv)

    from prowam_model.checkpoint import last_checkpoint
    from prowam_model.wam.closed_loop import evaluate_closed_loop
    from prowam_model.wam.eval import evaluate_wam
    from prowam_model.wam.train import load_wam_config, train_wam

    model_cfg, train_cfg = load_wam_config(args.config)
    if args.steps:
        train_cfg = dataclasses.replace(train_cfg, steps=args.steps)
    rows = []
    for variant in args.variants.split(","):
        run = args.out / variant
        done = args.reuse and (ckpt := last_checkpoint(run)) is not None and ckpt.name == f"{train_cfg.steps:06d}"
        if not done:
            if run.exists():
                import shutil

                shutil.rmtree(run)
            print(f"[{variant}] training {train_cfg.steps} steps", flush=True)
            train_wam(args.dataset, run, args.progress, dataclasses.replace(model_cfg, variant=variant), train_cfg)
        off = evaluate_wam(run, args.dataset)
        row = {
            "variant": variant,
            "action_l1": off["action"]["l1"],
            "action_mse": off["action"]["mse"],
            "gate_auroc": off["gate"].get("auroc"),
            "gate_accuracy": off["gate"].get("accuracy"),
        }
        if args.episodes:
            cl = evaluate_closed_loop(run, args.env, args.episodes, args.seed)
            row.update(success_rate=cl["success_rate"], **cl["stage_completion"])
        rows.append(row)
        print(f"[{variant}] {json.dumps(row)}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "comparison.json").write_text(json.dumps(rows, indent=2) + "\n")
    cols = [c for c in ("action_l1", "action_mse", "gate_auroc", "success_rate", "S_1", "S_2", "S_3") if c in rows[0]]
    print("| variant | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for r in rows:
        cells = ["n/a" if r.get(c) is None else f"{r[c]:.4f}" if "action" in c else f"{r[c]:.2f}" for c in cols]
        print(f"| {r['variant']} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
