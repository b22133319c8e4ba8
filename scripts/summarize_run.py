"""Print one table of what the quickstart measured (reads the metrics files under a runs folder).

.venv/bin/python scripts/summarize_run.py runs/sample
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def main(argv: list[str] | None = None) -> int:
    root = Path((argv or sys.argv[1:] or ["runs/sample"])[0])
    rows: list[tuple[str, str, str]] = []
    prog = _load(root / "progress" / "eval_progress" / "metrics.json")
    if prog:
        o = prog["overall"]
        rows += [
            ("stage 1 SS-DTPE", "held-out Spearman of s_t with time (VOC)", f"{o['spearman']:.3f}"),
            ("stage 1 SS-DTPE", "held-out Kendall", f"{o['kendall']:.3f}"),
            ("stage 1 SS-DTPE", "backward steps", f"{o['backward_fraction']:.3f}"),
        ]
    wam = _load(root / "wam" / "eval_wam" / "metrics.json")
    if wam:
        a, g = wam["action"], wam["gate"]
        rows += [
            ("stage 2 WAM", "held-out action-chunk L1 (dataset units)", f"{a['l1']:.4f}"),
            ("stage 2 WAM", "held-out action-chunk MSE", f"{a['mse']:.5f}"),
        ]
        if g.get("auroc") is not None:
            rows += [
                ("stage 2 HPIM", "gate AUROC vs weak labels (valid frames)", f"{g['auroc']:.3f}"),
                ("stage 2 HPIM", "gate accuracy", f"{g['accuracy']:.3f}"),
            ]
    cl = _load(root / "wam" / "eval_closed_loop" / "closed_loop.json")
    if cl:
        rows.append(
            ("closed loop", f"success rate ({cl['episodes']} episodes, {cl['env']})", f"{cl['success_rate']:.2f}")
        )
        if "success_ci95" in cl:
            lo, hi = cl["success_ci95"]
            rows.append(("closed loop", "success rate, 95% Wilson interval", f"[{lo:.2f}, {hi:.2f}]"))
        if cl.get("first_close_error_mm_median") is not None:
            close_mm = cl["first_close_error_mm_median"]
            rows.append(("closed loop", "median TCP-to-cube distance at first close (mm)", f"{close_mm:.1f}"))
        for name, value in cl["stage_completion"].items():
            stage = cl["stage_names"][int(name[2:]) - 1]
            rows.append(("closed loop", f"cumulative stage completion {name} (.. {stage})", f"{value:.2f}"))
    if not rows:
        print(f"{root}: no metrics found", file=sys.stderr)
        return 1
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    print(f"\n{'part':<{w0}}  {'metric':<{w1}}  value")
    print(f"{'-' * w0}  {'-' * w1}  -----")
    for part, metric, value in rows:
        print(f"{part:<{w0}}  {metric:<{w1}}  {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
